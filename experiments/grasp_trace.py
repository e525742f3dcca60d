"""Where does a locator policy's episode go wrong: its answer, or its head? (prints a table)

    python -m experiments.grasp_trace --ckpt outputs/<run>/export [--seed 2] [--episodes 100] [--start 0]
    python -m experiments.grasp_trace --summarize trace_a.jsonl trace_b.jsonl

Rolls a policy with a target locator (`policy.locator`) out on `tabletop` as the evaluation does
(chunks re-queried every `--replan-every` steps, the benchmark's scenes for `--seed`) and records, at
every query, the gripper's position, the target's true position and the answer the head acts on (the
first answer or the wrist refinement's). Per episode it keeps how far it got (the env's progress) and,
at the first query whose chunk closes the gripper, three distances: the answer from the target
(perception), the gripper from its own answer (control) and the gripper from the target (both). The
table groups episodes by the furthest stage they reached. Shards (`--start`, `--episodes`) run in
parallel processes and `--summarize` reads their JSONL together.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

STAGES = ("success", "lifted", "touched", "reached", "none")


class _Recorder:
    """`policy` as the evaluation runner drives it, noting at each query the gripper, the target and the
    answer the head acts on (the first answer, or the wrist refinement's)."""

    def __init__(self, policy, env, replan_every: int):
        self.policy, self.env, self.replan_every = policy, env, int(replan_every)
        self.log: list[dict] = []

    def reset(self) -> None:
        self.policy.reset()
        self.log = []

    def act_chunk(self, obs) -> np.ndarray:
        from anchoralign.models.grounding import GROUNDING_SCALE

        chunk = np.asarray(self.policy.act_chunk(obs))
        p = self.policy
        answer = p.episode_answer if p.episode_answer is not None else p.episode_grounding
        base, scene = self.env.base_env, self.env.scene
        self.log.append({"t": len(self.log) * min(self.replan_every, len(chunk)),
                         "eef": np.round(base.eef_pos, 4).tolist(),
                         "target": np.round(base.object_pos(scene.target), 4).tolist(),
                         "answer": np.round(answer[0].cpu().numpy() / GROUNDING_SCALE, 4).tolist(),
                         "grip": float(chunk[0, -1])})
        return chunk


def trace_episode(env, policy, spec, replan_every: int) -> dict:
    """One rollout of `policy` (a VLARolloutPolicy with a locator) in a tabletop benchmark env, through the
    evaluation runner's own episode loop (evaluation.runner.run_episode)."""
    from anchoralign.evaluation.runner import RolloutConfig, run_episode

    recorder = _Recorder(policy, env, replan_every)
    rec = run_episode(env, recorder, spec, RolloutConfig(replan_every=replan_every, measure_alignment=False)).record
    if rec.error:
        raise RuntimeError(f"episode {spec.episode} failed: {rec.error}")
    return {"episode": spec.episode, "seed": spec.seed, "instruction": rec.instruction, "success": rec.success,
            "steps": rec.steps, "progress": dict(rec.progress), "log": recorder.log}


def stage(rec: dict) -> str:
    p = rec["progress"]
    if rec["success"]:
        return "success"
    return next((s for s in ("lifted", "touched", "reached") if p.get(s)), "none")


def close_distances(rec: dict) -> dict[str, float] | None:
    """cm at the first query whose chunk closes the gripper (None: it never closed)."""
    close = next((e for e in rec["log"] if e["grip"] > 0.5), None)
    if close is None:
        return None
    eef, tgt, ans = (np.asarray(close[k], float) for k in ("eef", "target", "answer"))
    first = np.asarray(rec["log"][0]["answer"], float)
    t0 = np.asarray(rec["log"][0]["target"], float)
    return {"first_answer": float(np.linalg.norm(first[:2] - t0[:2]) * 100),
            "answer": float(np.linalg.norm(ans[:2] - tgt[:2]) * 100),
            "gripper_to_answer": float(np.linalg.norm(eef[:2] - ans[:2]) * 100),
            "gripper_to_target": float(np.linalg.norm(eef[:2] - tgt[:2]) * 100),
            "height_above_target": float((eef[2] - tgt[2]) * 100)}


def summarize(recs: list[dict]) -> str:
    rows = ["| furthest stage | episodes | closed | first answer off | answer off at close | gripper to its answer "
            "| gripper to target | gripper above target |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for s in STAGES + ("all",):
        group = [r for r in recs if s == "all" or stage(r) == s]
        if not group:
            continue
        d = [x for x in (close_distances(r) for r in group) if x is not None]
        med = {k: float(np.median([x[k] for x in d])) if d else float("nan") for k in
               ("first_answer", "answer", "gripper_to_answer", "gripper_to_target", "height_above_target")}
        rows.append(f"| {s} | {len(group)} | {len(d)} | {med['first_answer']:.2f} | {med['answer']:.2f} | "
                    f"{med['gripper_to_answer']:.2f} | {med['gripper_to_target']:.2f} | {med['height_above_target']:.2f} |")
    n = len(recs)
    return (f"{n} episodes, {sum(r['success'] for r in recs)} successes; medians in cm, at the first query whose chunk "
            "closes the gripper (x/y distances; height: the gripper's z minus the target's centre)\n" + "\n".join(rows))


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", help="a policy export folder or .ckpt with a target locator")
    ap.add_argument("--seed", type=int, default=2, help="the benchmark's scene seed")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--start", type=int, default=0, help="first episode index (shards)")
    ap.add_argument("--replan-every", type=int, default=4)
    ap.add_argument("--out", default="grasp_trace.jsonl", help="JSONL, appended to")
    ap.add_argument("--summarize", nargs="+", metavar="JSONL", help="only print the table of these traces")
    args = ap.parse_args(argv)
    if args.summarize:
        recs = [json.loads(line) for f in args.summarize for line in Path(f).read_text().splitlines() if line]
        table = summarize(recs)
        print(table)
        return table
    if not args.ckpt:
        raise SystemExit("--ckpt: give a policy export (or .ckpt), or --summarize JSONL...")
    import torch
    from tqdm.auto import tqdm

    from anchoralign.evaluation.benchmarks import load_benchmark
    from anchoralign.evaluation.runner import episode_specs
    from anchoralign.models.rollout import load_rollout_policy

    torch.set_num_threads(1)
    policy = load_rollout_policy(args.ckpt, replan_every=args.replan_every)
    if policy.policy.locator is None:
        raise SystemExit(f"{args.ckpt}: the policy has no target locator (policy.locator); nothing to trace")
    bench = load_benchmark("tabletop", episodes=args.start + args.episodes)
    bench.seed = args.seed
    env = bench.make_env()
    recs = []
    try:
        with open(args.out, "a") as f:
            for spec in tqdm(episode_specs(bench)[args.start:], desc="grasp trace", unit="ep"):
                rec = trace_episode(env, policy, spec, args.replan_every)
                f.write(json.dumps(rec) + "\n")
                f.flush()
                recs.append(rec)
    finally:
        env.close()
    table = summarize(recs)
    print(table)
    return table


if __name__ == "__main__":
    main()
