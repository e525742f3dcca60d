"""One grid run evaluates itself: the perturbation suites, CKA, probes and the language-action diagnostic.

``sweeps/paper.yaml`` hangs :func:`evaluate_run` under ``after_train.paper``; ``train_policy`` calls
it after training and export with the run directory and puts the returned dict into
``metrics.json`` under ``paper``. What it measures (the issue-18 list):

- rollouts of the exported policy on each benchmark in ``benchmarks`` (``{name: episodes per cell}``)
  into ``eval/<name>/`` (``results.json``, ``episodes.jsonl``), which ``analysis/aggregate.py`` reads;
- text-token CKA per layer against the pretrained VLM (``analysis/cka.py``) into ``analysis/cka/``;
- linear-probe R² per layer (``analysis/probes.py``) into ``analysis/probes/``;
- the language-action diagnostic on dataset frames (``analysis/diagnostic.py``, direction axis) into
  ``analysis/diagnostic/``, and from the rollouts of ``alignment_benchmark`` the per-rollout alignment
  of the language reading with the executed chunk and its Pearson r with success.

Held-out VQA accuracy after finetuning and its curve during it come from the ``VQARetention``
callback of the default callbacks (``vqa_curve``, ``vqa_accuracy_final`` in ``metrics.json``).

Resumable step by step: ``paper_run.json`` in the run directory records each finished step with
the parameters it ran with; a re-run (an interrupted job requeued, or the same grid command again)
skips a step whose parameters and output file are unchanged and redoes any other.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

log = logging.getLogger(__name__)

STATE_FILE = "paper_run.json"
ANALYSES = ("cka", "probes", "diagnostic")


@dataclass
class StepRecord:
    """One finished step of a run's self-evaluation (the cache entry in paper_run.json)."""

    params: dict[str, Any]
    output: str  # the file whose presence (with equal params) means the step is done
    wall_s: float
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass
class RunPlan:
    """What one run measures after training; checked before any rollout."""

    benchmarks: dict[str, int]  # benchmark name -> episodes per cell
    analyses: dict[str, dict[str, Any]]  # cka | probes | diagnostic -> keyword arguments of its run()
    alignment_benchmark: str | None
    workers: int = 2
    max_steps: int | None = None  # per-episode horizon; None: each benchmark's own
    device: str = "cpu"

    def __post_init__(self) -> None:
        from anchoralign.evaluation.benchmarks import available_benchmarks

        known = available_benchmarks()
        for name, n in self.benchmarks.items():
            if name not in known:
                raise ValueError(f"after_train.paper.benchmarks names {name!r}, which is not a conf/benchmark/ file "
                                 f"({', '.join(known)})")
            if isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ValueError(f"after_train.paper.benchmarks.{name} must be an episode count >= 1, got {n!r}")
        unknown = set(self.analyses) - set(ANALYSES)
        if unknown:
            raise ValueError(f"after_train.paper.analyses: unknown {sorted(unknown)}; known: {', '.join(ANALYSES)}")
        if self.alignment_benchmark is not None and self.alignment_benchmark not in self.benchmarks:
            raise ValueError(f"after_train.paper.alignment_benchmark={self.alignment_benchmark!r} is not among the "
                             f"benchmarks it runs ({', '.join(self.benchmarks)}); add it there or set it to null")
        if int(self.workers) < 1:
            raise ValueError(f"after_train.paper.workers must be >= 1, got {self.workers}")
        if self.max_steps is not None and int(self.max_steps) < 1:
            raise ValueError(f"after_train.paper.max_steps must be >= 1 or null, got {self.max_steps}")


# ----------------------------------------------------------------------------- the step cache
class _State:
    def __init__(self, run_dir: Path):
        self.path = run_dir / STATE_FILE
        self.run_dir = run_dir
        self.steps: dict[str, StepRecord] = {}
        if self.path.is_file():
            try:
                raw = json.loads(self.path.read_text())
                self.steps = {k: StepRecord(**v) for k, v in raw.get("steps", {}).items()}
            except (OSError, json.JSONDecodeError, TypeError):
                log.warning("%s is unreadable; redoing every evaluation step", self.path)

    def done(self, key: str, params: dict[str, Any]) -> StepRecord | None:
        rec = self.steps.get(key)
        if rec is not None and rec.params == params and (self.run_dir / rec.output).is_file():
            return rec
        return None

    def record(self, key: str, rec: StepRecord) -> None:
        self.steps[key] = rec
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"steps": {k: asdict(v) for k, v in self.steps.items()}}, indent=2, default=str))
        os.replace(tmp, self.path)  # atomic: a kill leaves the previous state, never half a file


def _step(state: _State, key: str, params: dict[str, Any], output: str,
          work: Callable[[], dict[str, Any]]) -> StepRecord:
    rec = state.done(key, params)
    if rec is not None:
        log.info("paper run: %s already done (%s); skipped", key, output)
        return rec
    t0 = time.perf_counter()
    summary = work()
    rec = StepRecord(params=params, output=output, wall_s=round(time.perf_counter() - t0, 2), summary=summary)
    state.record(key, rec)
    log.info("paper run: %s done in %.1f s", key, rec.wall_s)
    return rec


# ----------------------------------------------------------------------------- the steps
def _rollouts(export_dir: str, run_dir: Path, name: str, episodes: int, plan: RunPlan) -> dict[str, Any]:
    from anchoralign.evaluation.runner import evaluate

    res = evaluate(export_dir, name, episodes=episodes, workers=int(plan.workers), out_dir=run_dir / "eval" / name,
                   videos_per_cell=0, max_steps=plan.max_steps, progress=False, measure_alignment=True,
                   checkpoint_name=export_dir)
    env_steps = sum(c.mean_steps * c.episodes for c in res.cells)
    return {"episodes": int(res.summary.get("episodes", 0)), "env_steps": int(round(env_steps)),
            "success": res.summary.get("pooled"), "wall_s": round(res.wall_s, 2)}


def rollout_alignment(episodes_jsonl: str | Path) -> dict[str, Any]:
    """Per-rollout alignment (language reading == executed chunk's direction, averaged over the
    rollout's queries) and its Pearson r with success, from an evaluation's ``episodes.jsonl``."""
    from anchoralign.analysis.diagnostic import pearson

    rows = [json.loads(line) for line in Path(episodes_jsonl).read_text().splitlines() if line.strip()]
    scored = [(float(r["alignment"]), float(bool(r["success"]))) for r in rows if r.get("alignment") is not None]
    corr = pearson([a for a, _ in scored], [s for _, s in scored])
    return {"rollouts": len(rows), "rollouts_with_alignment": len(scored),
            "alignment_mean": sum(a for a, _ in scored) / len(scored) if scored else None,
            "success": sum(bool(r["success"]) for r in rows) / len(rows) if rows else None,
            "pearson_r": corr.r, "pearson_note": corr.note}


def _analysis(name: str, export_dir: str, run_dir: Path, seed: int, kwargs: dict[str, Any], device: str) -> dict[str, Any]:
    import importlib

    from anchoralign.analysis.report import write_result

    fn = getattr(importlib.import_module(f"anchoralign.analysis.{name}"), "run")
    out = run_dir / "analysis" / name
    result = fn(out_dir=str(out), ckpt={"policy": export_dir}, device=device, seed=seed, **kwargs)
    write_result(result, out, tensorboard=False)
    return _analysis_summary(name, result.data)


def _analysis_summary(name: str, data: Mapping[str, Any]) -> dict[str, Any]:
    """The scalars the grid aggregates (per-layer values as L01.. keys so they reduce over seeds)."""
    m = data["models"]["policy"]
    if name == "cka":
        return {"mean": m["mean"], "last_layer": m["last_layer"],
                "per_layer": {f"L{i:02d}": v for i, v in enumerate(m["per_layer"], start=1)}}
    if name == "probes":
        return {"peak_r2": m["peak_r2"], "peak_r2_layer": m["peak_r2_layer"],
                "r2_per_layer": {f"L{i:02d}": v for i, v in enumerate(m["action_r2"], start=1)},
                "best_direction_acc_id": m.get("best_direction_acc_id"),
                "best_direction_acc_held_out": m.get("best_direction_acc_held_out")}
    axes = m["dataset"]["axes"]
    return {ax: {k: v for k, v in sc.items() if k in ("alignment", "language_accuracy", "action_accuracy", "frames")}
            for ax, sc in axes.items()}


def evaluate_run(run_dir: str, export_dir: str, seed: int = 0, benchmarks: Mapping[str, int] | None = None,
                 analyses: Mapping[str, Mapping[str, Any]] | None = None, alignment_benchmark: str | None = None,
                 workers: int = 2, max_steps: int | None = None, device: str = "cpu") -> dict[str, Any]:
    """Run every step of the plan that is not done yet; returns the scalars for ``metrics.json``."""
    plan = RunPlan(benchmarks={str(k): v for k, v in (benchmarks or {}).items()},
                   analyses={str(k): dict(v or {}) for k, v in (analyses or {}).items()},
                   alignment_benchmark=alignment_benchmark, workers=int(workers),
                   max_steps=None if max_steps is None else int(max_steps), device=device)
    rd = Path(run_dir)
    state = _State(rd)
    out: dict[str, Any] = {"rollouts": {}, "wall_s": {}}
    for name, n in plan.benchmarks.items():
        rec = _step(state, f"eval/{name}", {"episodes": n, "max_steps": plan.max_steps},
                    f"eval/{name}/results.json", lambda name=name, n=n: _rollouts(export_dir, rd, name, n, plan))
        out["rollouts"][name] = rec.summary
        out["wall_s"][f"eval/{name}"] = rec.wall_s
    if plan.alignment_benchmark is not None:
        out["rollout_alignment"] = {"benchmark": plan.alignment_benchmark,
                                    **rollout_alignment(rd / "eval" / plan.alignment_benchmark / "episodes.jsonl")}
    for name, kwargs in plan.analyses.items():
        rec = _step(state, f"analysis/{name}", {"seed": int(seed), **kwargs}, f"analysis/{name}/results.json",
                    lambda name=name, kwargs=kwargs: _analysis(name, export_dir, rd, int(seed), kwargs, plan.device))
        out[name] = rec.summary
        out["wall_s"][f"analysis/{name}"] = rec.wall_s
    return out
