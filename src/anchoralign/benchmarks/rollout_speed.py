"""Rollout cost per env step on `tabletop`: what a rollout pays for frames and language readings.

    python -m anchoralign.benchmarks.rollout_speed [--ckpt RUN/export] [--episodes 6] [--replan-every 4]

Two ways of rolling the same policy out through the evaluation's own episode loop
(`evaluation.runner.run_episode`, alignment measured as `eval.py` does):

- `every frame, two passes`: the env renders both cameras at every step, and the language reading
  after each query runs the backbone again (as rollouts did before `TabletopConfig.lazy_frames` and
  the reuse of the query's pass in `VLARolloutPolicy.diagnose`);
- `frames when read, one pass`: the benchmark env as shipped (frames rendered only when the policy
  or a video reads them) and the reading taken from the query's own pass.

The two alternate episode by episode on the same scenes (episode k in one way, then the same
episode in the other, the order flipped every episode), so load on a shared machine falls on both
alike; the table gives ms per env step, s per episode and the ratio. Success and alignment must
agree episode by episode (the same actions are taken; `same outcome` counts it). Without `--ckpt`
the default policy at its initial weights is timed (unit action bounds: its episodes run to the
horizon, so only the per-step figures mean anything).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

WAYS = ("every frame, two passes", "frames when read, one pass")


class _SecondPass:
    """The policy as before: its language reading asks the backbone again (a copy of the observation
    is not the one the query saw, so no pass is reused)."""

    def __init__(self, inner):
        self.inner, self.chunk_size = inner, inner.chunk_size
        if hasattr(inner, "normalize_actions"):
            self.normalize_actions = inner.normalize_actions

    def reset(self) -> None:
        self.inner.reset()

    def act_chunk(self, obs):
        return self.inner.act_chunk(obs)

    def diagnose(self, obs):
        from anchoralign.sim.tabletop import Observation

        return self.inner.diagnose(Observation(dict(obs.images), obs.proprio, obs.instruction))


def measure(ckpt: str | None, episodes: int, replan_every: int, seed: int) -> list[dict]:
    import torch

    from anchoralign.evaluation.benchmarks import load_benchmark
    from anchoralign.evaluation.runner import RolloutConfig, episode_specs, run_episode
    from anchoralign.models.rollout import load_rollout_policy

    from .serving import default_export

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        path = ckpt or str(default_export(Path(tmp) / "export"))
        policy = load_rollout_policy(path, replan_every=replan_every)
    bench = load_benchmark("tabletop", episodes)
    bench.seed = seed
    eager = dataclasses.replace(bench, env=dict(bench.env, lazy_frames=False))
    envs = {WAYS[0]: eager.make_env(), WAYS[1]: bench.make_env()}
    pols = {WAYS[0]: _SecondPass(policy), WAYS[1]: policy}
    cfg = RolloutConfig(replan_every=replan_every)
    rows = {w: {"way": w, "episodes": 0, "steps": 0, "wall_s": 0.0, "outcomes": []} for w in WAYS}
    try:
        for k, spec in enumerate(episode_specs(bench)):
            for w in (WAYS if k % 2 == 0 else WAYS[::-1]):
                t0 = time.perf_counter()
                rec = run_episode(envs[w], pols[w], spec, cfg).record
                if rec.error:
                    raise RuntimeError(f"episode {spec.episode} ({w}) failed: {rec.error}")
                r = rows[w]
                r["wall_s"] += time.perf_counter() - t0
                r["episodes"] += 1
                r["steps"] += rec.steps
                r["outcomes"].append((rec.success, rec.steps, rec.alignment))
    finally:
        for e in envs.values():
            e.close()
    same = sum(a == b for a, b in zip(rows[WAYS[0]]["outcomes"], rows[WAYS[1]]["outcomes"]))
    out = []
    for w in WAYS:
        r = rows[w]
        out.append({"way": w, "episodes": r["episodes"], "steps": r["steps"],
                    "ms_per_step": 1000 * r["wall_s"] / max(1, r["steps"]),
                    "s_per_episode": r["wall_s"] / max(1, r["episodes"]), "same_outcome": same})
    return out


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ckpt", default=None, help="an export or .ckpt (default: the default policy at its initial weights)")
    p.add_argument("--episodes", type=int, default=6, help="episodes, each rolled out both ways")
    p.add_argument("--replan-every", type=int, default=4)
    p.add_argument("--seed", type=int, default=5, help="benchmark seed (the scenes)")
    a = p.parse_args(argv)
    if a.episodes < 1:
        raise SystemExit("--episodes must be >= 1")
    rows = measure(a.ckpt, a.episodes, a.replan_every, a.seed)
    base, load = rows[0]["ms_per_step"], os.getloadavg()
    print(f"tabletop rollouts, {a.ckpt or 'default policy, initial weights'}, replan_every {a.replan_every}, "
          f"{os.cpu_count()} CPUs, load average {load[0]:.2f}; same outcome in {rows[0]['same_outcome']}/{a.episodes} "
          "episodes")
    print(f"{'way':<28} {'episodes':>8} {'steps':>7} {'ms/step':>8} {'s/episode':>10} {'speed-up':>9}")
    for r in rows:
        print(f"{r['way']:<28} {r['episodes']:>8} {r['steps']:>7} {r['ms_per_step']:>8.1f} {r['s_per_episode']:>10.2f} "
              f"{base / r['ms_per_step']:>8.2f}x")
    return rows


if __name__ == "__main__":
    main()
