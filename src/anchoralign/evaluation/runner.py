"""Rollouts: episodes of every cell across worker processes, into `Results`.

Each worker builds its env once (the benchmark's factory) and its policy once (a picklable
factory), then runs episodes. A chunk of K actions is executed open-loop, or only its first
`replan_every` actions before the policy is queried again. An episode that raises is recorded as
failed with its error and the env is rebuilt; the other episodes go on. A worker process that dies
takes its in-flight episodes down; they are retried once in a fresh pool, then recorded as failed.

`evaluate(...)` is the function train.py's eval_at_end and eval.py call.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from anchoralign.sim.perturbations import EpisodeSpec

from .benchmarks import BenchmarkSpec, load_benchmark
from .reference_policies import CheckpointError, make_factory, validate_policy
from .results import EpisodeRecord, Results, make_results
from .writer import summary_writer

log = logging.getLogger(__name__)


@dataclass
class RolloutConfig:
    replan_every: int | None = None  # None: execute the whole chunk open-loop
    max_steps: int | None = None  # None: the env's horizon
    measure_alignment: bool = True  # when the policy offers diagnose(obs)

    def __post_init__(self):
        if self.replan_every is not None and int(self.replan_every) < 1:
            raise ValueError(f"replan_every must be >= 1 (or null for open-loop chunks), got {self.replan_every}")
        if self.max_steps is not None and int(self.max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")


@dataclass
class EpisodeOutput:
    record: EpisodeRecord
    frames: np.ndarray | None = None  # [T, H, W, 3] uint8 (front | wrist side by side)


# ---- one episode ---------------------------------------------------------------------------------

def _direction_label(chunk: np.ndarray, policy: Any) -> int | None:
    """The direction class of the executed chunk (the align loss's labeler), or None."""
    try:
        import torch

        from anchoralign.objectives.labels import direction_labels
    except ImportError:
        return None
    a = chunk
    if hasattr(policy, "normalize_actions"):  # labels are defined on normalised actions
        a = np.asarray(policy.normalize_actions(chunk))
    lab = direction_labels(torch.as_tensor(a[None], dtype=torch.float32))
    v = int(lab.reshape(-1)[0])
    return None if v < 0 else v


def _frame(obs) -> np.ndarray:
    ims = [obs.images[k] for k in ("front", "wrist") if k in obs.images] or list(obs.images.values())
    return np.concatenate(ims, axis=1)


def run_episode(env: Any, policy: Any, spec: EpisodeSpec, cfg: RolloutConfig) -> EpisodeOutput:
    t0 = time.perf_counter()
    frames: list[np.ndarray] = []
    steps, success, instruction = 0, False, ""
    matches: list[bool] = []
    try:
        obs = env.reset_episode(spec)
        instruction = getattr(obs, "instruction", "")
        policy.reset()
        horizon = int(cfg.max_steps or env.max_steps)
        if spec.record_video:
            frames.append(_frame(obs))
        queue: list[np.ndarray] = []
        diagnose = getattr(policy, "diagnose", None) if cfg.measure_alignment else None
        reset_hook = getattr(env, "consume_policy_reset", None)
        while steps < horizon:
            if not queue:
                chunk = np.asarray(policy.act_chunk(obs), dtype=np.float64)
                if chunk.ndim != 2 or chunk.shape[1] != 7:
                    raise CheckpointError(f"policy returned a chunk of shape {chunk.shape}; expected [K, 7]")
                n = chunk.shape[0] if cfg.replan_every is None else min(int(cfg.replan_every), chunk.shape[0])
                queue = list(chunk[:n])
                if diagnose is not None:
                    word_id = diagnose(obs)  # the language head's answer to the diagnostic question
                    label = _direction_label(chunk[:n], policy)
                    if word_id is not None and label is not None:
                        matches.append(int(word_id) == label)
            obs, success, done = env.step(queue.pop(0))
            steps += 1
            if reset_hook is not None and reset_hook():  # a chain moved to its next subtask (CALVIN)
                policy.reset()
                queue = []
            if spec.record_video:
                frames.append(_frame(obs))
            if success or done:
                break
        rec = EpisodeRecord(
            spec.suite, spec.axis, spec.level, spec.episode, spec.seed, bool(success), steps, instruction,
            None, dict(getattr(env, "params", {})), float(np.mean(matches)) if matches else None,
            time.perf_counter() - t0, progress=dict(getattr(env, "progress", None) or {}),
        )
    except Exception as e:  # one bad episode must not end the evaluation
        err = f"{type(e).__name__}: {e}"
        log.warning("episode %s/%s/L%d #%d failed: %s", spec.suite, spec.axis, spec.level, spec.episode, err)
        rec = EpisodeRecord(
            spec.suite, spec.axis, spec.level, spec.episode, spec.seed, False, steps, instruction,
            err + "\n" + traceback.format_exc(limit=4), dict(getattr(env, "params", {}) or {}), None,
            time.perf_counter() - t0,
        )
        rec.params["crashed"] = True
    return EpisodeOutput(rec, np.stack(frames) if frames else None)


# ---- workers -------------------------------------------------------------------------------------

_WORKER: dict[str, Any] = {}


def _worker_init(bench: BenchmarkSpec, factory: Callable, cfg: RolloutConfig) -> None:
    try:
        import torch

        torch.set_num_threads(1)  # one core per worker
    except ImportError:  # pragma: no cover
        pass
    env = bench.make_env()
    _WORKER.update(bench=bench, env=env, policy=factory(env), cfg=cfg, factory=factory)


def _worker_run(spec: EpisodeSpec) -> EpisodeOutput:
    out = run_episode(_WORKER["env"], _WORKER["policy"], spec, _WORKER["cfg"])
    if out.record.error is not None:
        _rebuild_env()
    return out


def _rebuild_env() -> None:
    """After a crash the env may be in any state: build a fresh one (and its policy, e.g. the expert)."""
    try:
        _WORKER["env"].close()
    except Exception:
        pass
    _WORKER["env"] = _WORKER["bench"].make_env()
    _WORKER["policy"] = _WORKER["factory"](_WORKER["env"])


def episode_specs(bench: BenchmarkSpec, videos_per_cell: int = 0) -> list[EpisodeSpec]:
    specs = []
    for c in bench.cells:
        opts = dict(bench.axis_options.get(c.axis, {}))
        for k in range(bench.episodes_per_cell):
            specs.append(EpisodeSpec(c.suite, c.axis, c.level, k, bench.episode_seed(c.suite, k), opts, k < videos_per_cell))
    return specs


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, unit="ep", disable=not enabled, dynamic_ncols=True)


def run_specs(
    bench: BenchmarkSpec,
    factory: Callable,
    specs: Sequence[EpisodeSpec],
    cfg: RolloutConfig,
    workers: int = 1,
    start_method: str = "spawn",
    progress: bool = True,
    local: tuple[Any, Any] | None = None,
) -> list[EpisodeOutput]:
    """Run `specs`; `local` = (env, policy) already built in this process (used when workers == 1)."""
    outs: list[EpisodeOutput] = []
    bar = _progress(len(specs), bench.name, progress)
    n_ok = 0

    def _done(o: EpisodeOutput) -> None:
        nonlocal n_ok
        outs.append(o)
        n_ok += o.record.success
        bar.update(1)
        bar.set_postfix_str(f"{o.record.axis} L{o.record.level} | success {n_ok}/{len(outs)}")

    if workers <= 1:
        if local is None:
            env = bench.make_env()
            local = (env, factory(env))
        env, policy = local
        for s in specs:
            o = run_episode(env, policy, s, cfg)
            if o.record.error is not None:  # a fresh env for the next episode
                try:
                    env.close()
                except Exception:
                    pass
                env = bench.make_env()
                policy = factory(env)
            _done(o)
        bar.close()
        return outs

    pending = list(specs)
    attempts: dict[int, int] = {}
    ctx = mp.get_context(start_method)
    while pending:
        failed: list[tuple[EpisodeSpec, str]] = []
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init,
                                 initargs=(bench, factory, cfg)) as pool:
            futs = {pool.submit(_worker_run, s): s for s in pending}
            for f in as_completed(futs):
                s = futs[f]
                try:
                    _done(f.result())
                except BrokenProcessPool as e:
                    failed.append((s, f"worker process died: {e}"))
                except Exception as e:  # pickling errors and the like
                    failed.append((s, f"{type(e).__name__}: {e}"))
        pending = []
        for s, err in failed:
            attempts[id(s)] = attempts.get(id(s), 0) + 1
            if attempts[id(s)] < 2:
                pending.append(s)
            else:
                rec = EpisodeRecord(s.suite, s.axis, s.level, s.episode, s.seed, False, 0, "", err, {"crashed": True})
                _done(EpisodeOutput(rec))
        if pending:
            log.warning("a worker died; retrying %d in-flight episodes in a fresh pool", len(pending))
    bar.close()
    return outs


# ---- the public entry point -----------------------------------------------------------------------

def evaluate(
    policy: Any,
    benchmark: Any,
    episodes: int | None = None,
    workers: int = 1,
    out_dir: str | Path | None = None,
    logger: Any = None,
    replan_every: int | None = None,
    videos_per_cell: int = 0,
    max_steps: int | None = None,
    seed: int | None = None,
    start_method: str = "spawn",
    progress: bool = True,
    checkpoint_name: str | None = None,
    global_step: int = 0,
    measure_alignment: bool = True,
) -> Results:
    """Score `policy` on `benchmark`.

    policy: "expert" | "random" | a checkpoint path | a RolloutPolicy | a factory `f(env) -> policy`.
    benchmark: a name (conf/benchmark/<name>.yaml), the composed config node, or a BenchmarkSpec.
    Writes results.json/.md, episodes.jsonl, videos and the radar plot to `out_dir` when given,
    and scalars/videos/figure to `logger` (a Lightning TensorBoardLogger or a SummaryWriter).
    """
    if int(workers) < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if int(videos_per_cell) < 0:
        raise ValueError(f"videos_per_cell must be >= 0, got {videos_per_cell}")
    bench = load_benchmark(benchmark, episodes)
    if seed is not None:
        bench.seed = int(seed)
    bench.check_requirements()
    cfg = RolloutConfig(replan_every=replan_every, max_steps=max_steps, measure_alignment=measure_alignment)
    factory = make_factory(policy, seed=bench.seed)
    name = checkpoint_name or getattr(factory, "name", None) or str(policy)

    # Validate on a real first observation before any rollout (shape, dims, finiteness).
    env = bench.make_env()
    try:
        pol = factory(env)
        specs = episode_specs(bench, videos_per_cell)
        obs = env.reset_episode(specs[0])
        validate_policy(pol, obs)
    except Exception:
        env.close()
        raise
    t0 = time.perf_counter()
    if int(workers) > 1:
        env.close()
        outs = run_specs(bench, factory, specs, cfg, int(workers), start_method, progress)
    else:
        outs = run_specs(bench, factory, specs, cfg, 1, start_method, progress, local=(env, pol))
        env.close()
    wall = time.perf_counter() - t0
    order = [c.key for c in bench.cells]
    rank = {(s.suite, s.axis, s.level, s.episode): i for i, s in enumerate(specs)}
    outs.sort(key=lambda o: rank.get((o.record.suite, o.record.axis, o.record.level, o.record.episode), 0))
    records = [o.record for o in outs]
    res = make_results(bench.name, name, bench.episodes_per_cell, records, order, wall, int(workers))
    res.summary["wall_s_per_100_episodes"] = round(100.0 * wall / max(1, len(records)), 2)
    res.summary["replan_every"] = replan_every
    chains = _chain_summary(records)
    if chains:
        res.summary["chains"] = chains
    if out_dir is not None:
        out = Path(out_dir)
        res.save(out, records)
        from .plots import radar_plot
        from .video import write_videos

        write_videos(outs, out / "videos", logger=logger, tag=f"eval/{bench.name}", step=global_step)
        radar_plot(res, out / "radar.png", logger=logger, tag=f"eval/{bench.name}/radar", step=global_step)
    if logger is not None:
        log_scalars(res, logger, global_step)
    return res


def _chain_summary(records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """CALVIN-style SR@k and average length per cell, for envs that report `completed` subtasks."""
    from anchoralign.sim.calvin.protocol import chain_metrics

    by_cell: dict[str, list[int]] = {}
    for r in records:
        if "completed" in r.params:
            by_cell.setdefault(f"{r.suite}/{r.axis}/L{r.level}", []).append(int(r.params["completed"]))
        elif r.error is not None and by_cell:
            by_cell.setdefault(f"{r.suite}/{r.axis}/L{r.level}", []).append(0)
    return {k: chain_metrics(v) for k, v in by_cell.items()}


def log_scalars(res: Results, logger: Any, step: int = 0) -> None:
    w = summary_writer(logger)
    if w is None:
        return
    b = res.benchmark
    for c in res.cells:
        w.add_scalar(f"eval/{b}/{c.suite}/{c.axis}/L{c.level}/success", c.success_rate, step)
        if c.alignment is not None:
            w.add_scalar(f"eval/{b}/{c.suite}/{c.axis}/L{c.level}/alignment", c.alignment, step)
    for k in ("mean_over_cells", "pooled", "clean", "axis_mean"):
        if res.summary.get(k) is not None:
            w.add_scalar(f"eval/{b}/{k}", res.summary[k], step)
    for ax, v in res.summary.get("per_axis", {}).items():
        w.add_scalar(f"eval/{b}/axis/{ax}", v["success_rate"], step)
    for k, v in res.summary.get("progress", {}).items():
        w.add_scalar(f"eval/{b}/progress/{k}", v, step)
    w.flush()
