"""Multi-seed statistics of a Hydra multirun: mean ± std per arm, with the number of seeds.

``python analyze.py analysis=aggregate dir=MULTIRUN_DIR`` reads every job directory of a multirun
(one with ``.hydra/overrides.yaml``), takes its scalars from ``metrics.json`` and from
``eval/<benchmark>/results.json`` (the summary of each benchmark), and groups the jobs into arms:
an arm is a job's overrides without the seed, restricted to the overrides whose value differs
between jobs (a constant override such as ``trainer.max_steps=5`` names no arm). Each metric is then
reduced to mean, sample standard deviation (``ddof=1``; none for a single seed) and n over the arm's
seeds, and written as ``aggregate.md`` (the paper's multi-seed table: ``mean ± std``),
``aggregate.csv`` and ``aggregate.json``.
"""

from __future__ import annotations

import csv
import fnmatch
import json
import math
import statistics
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import yaml

from anchoralign.evaluation.results import Results

SEED_KEYS = ("seed",)  # override keys that index repeats of one arm, not arms
IGNORED_KEYS = ("sweep", "ckpt_path")  # overrides that never name an arm
IGNORED_PREFIXES = ("hydra.", "paths.")


@dataclass
class Job:
    """One finished (or partly finished) sweep point."""

    path: Path
    overrides: dict[str, str]
    seed: str | None
    metrics: dict[str, float]


@dataclass
class Stat:
    mean: float
    std: float | None  # sample std over seeds; None when n == 1
    n: int
    values: list[float] = field(default_factory=list)


@dataclass
class ArmStats:
    arm: str
    overrides: dict[str, str]
    seeds: list[str]
    jobs: list[str]
    metrics: dict[str, Stat]


@dataclass
class Aggregate:
    dir: str
    arms: list[ArmStats]
    metric_names: list[str]
    missing: list[str]  # job dirs without any metrics (still running, or failed)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _flatten(prefix: str, obj: Any, out: dict[str, float]) -> None:
    """Numeric leaves of nested dicts as ``prefix/key/...``; bools and non-numbers are skipped."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(f"{prefix}/{k}" if prefix else str(k), v, out)
    elif isinstance(obj, (int, float)) and not isinstance(obj, bool) and math.isfinite(obj):
        out[prefix] = float(obj)


def _parse_override(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep:
        raise ValueError(f"override {text!r} has no '='")
    return key, value


def _arm_key(key: str) -> str:
    return key.lstrip("+~")


def read_job(job_dir: Path) -> Job:
    """Overrides, seed and scalar metrics of one job directory."""
    raw = yaml.safe_load((job_dir / ".hydra" / "overrides.yaml").read_text()) or []
    overrides = dict(_parse_override(str(o)) for o in raw)
    seed = next((v for k, v in overrides.items() if _arm_key(k) in SEED_KEYS), None)
    metrics: dict[str, float] = {}
    results = sorted(job_dir.glob("eval/*/results.json"))
    mfile = job_dir / "metrics.json"
    if mfile.is_file():
        data = json.loads(mfile.read_text())
        if results and isinstance(data, dict):
            data.pop("eval", None)  # a copy of the results.json summary read below
        _flatten("", data, metrics)
    for rfile in results:
        res = Results.load(rfile)
        _flatten(f"eval/{res.benchmark}", res.summary, metrics)
    return Job(path=job_dir, overrides=overrides, seed=seed, metrics=metrics)


def find_jobs(multirun_dir: Path) -> list[Path]:
    """Job directories under a multirun dir (any depth, so custom ``hydra.sweep.subdir`` works)."""
    if not multirun_dir.is_dir():
        raise FileNotFoundError(f"dir={multirun_dir}: no such directory; give the multirun's sweep dir (multirun/…)")
    jobs = sorted(
        (p.parent.parent for p in multirun_dir.rglob(".hydra/overrides.yaml") if ".submitit" not in p.parts),
        key=lambda p: (len(p.parts), _natural(p.name)),
    )
    if not jobs:
        raise FileNotFoundError(f"dir={multirun_dir} holds no job directory (no */.hydra/overrides.yaml)")
    return jobs


def _natural(name: str) -> tuple[int, str]:
    return (int(name), "") if name.isdigit() else (1 << 30, name)


def _arm_overrides(jobs: Sequence[Job]) -> list[dict[str, str]]:
    keys = sorted({k for j in jobs for k in j.overrides})
    varying = [
        k
        for k in keys
        if _arm_key(k) not in SEED_KEYS
        and _arm_key(k) not in IGNORED_KEYS
        and not _arm_key(k).startswith(IGNORED_PREFIXES)
        and len({j.overrides.get(k) for j in jobs}) > 1
    ]
    return [{_arm_key(k): j.overrides[k] for k in varying if k in j.overrides} for j in jobs]


def _label(arm: dict[str, str]) -> str:
    if not arm:
        return "all"
    if list(arm) == ["experiment"]:
        return arm["experiment"]
    return " ".join(f"{k}={v}" for k, v in arm.items())


def _stat(values: list[float]) -> Stat:
    return Stat(
        mean=statistics.fmean(values),
        std=statistics.stdev(values) if len(values) > 1 else None,
        n=len(values),
        values=values,
    )


def aggregate(multirun_dir: str | Path, metrics: Iterable[str] | None = None,
              finished_only: bool = False) -> Aggregate:
    """Group a multirun's jobs into arms and reduce every metric (``metrics``: fnmatch patterns).
    ``finished_only``: count only jobs that wrote their metrics.json (a training run's last file), so that a
    run still evaluating itself is not read from the suites it has done so far; it is listed as missing."""
    root = Path(multirun_dir)
    jobs = [read_job(p) for p in find_jobs(root)]

    def counted(j: Job) -> bool:
        return bool(j.metrics) and (not finished_only or (j.path / "metrics.json").is_file())

    with_metrics = [j for j in jobs if counted(j)]
    missing = [str(j.path.relative_to(root)) for j in jobs if not counted(j)]
    if not with_metrics:
        raise FileNotFoundError(f"no job under {root} has metrics.json or eval/*/results.json yet")
    patterns = list(metrics) if metrics else ["*"]
    names = sorted({m for j in with_metrics for m in j.metrics if any(fnmatch.fnmatch(m, p) for p in patterns)})
    arms: dict[str, tuple[dict[str, str], list[Job]]] = {}
    for job, arm in zip(with_metrics, _arm_overrides(with_metrics)):
        arms.setdefault(_label(arm), (arm, []))[1].append(job)
    out = []
    for label, (arm, members) in arms.items():
        # A metric only some arms have (co-training's VQA loss, a warm-up's stage times) is left out of the others.
        values = {m: [j.metrics[m] for j in members if m in j.metrics] for m in names}
        stats = {m: _stat(v) for m, v in values.items() if v}
        out.append(
            ArmStats(
                arm=label,
                overrides=arm,
                seeds=[j.seed if j.seed is not None else "-" for j in members],
                jobs=[str(j.path.relative_to(root)) for j in members],
                metrics=stats,
            )
        )
    return Aggregate(dir=str(root), arms=out, metric_names=names, missing=missing)


def _fmt(s: Stat | None, digits: int) -> str:
    if s is None:
        return "–"
    return f"{s.mean:.{digits}f}" if s.std is None else f"{s.mean:.{digits}f} ± {s.std:.{digits}f}"


def to_markdown(agg: Aggregate, digits: int = 4, max_columns: int = 8, table: Sequence[str] | None = None) -> str:
    """Arms as rows and metrics as columns (the paper's layout); transposed when there are many metrics.

    ``table``: fnmatch patterns of the metrics shown (all when None); CSV and JSON keep every metric."""
    names = [m for m in agg.metric_names if table is None or any(fnmatch.fnmatch(m, p) for p in table)]
    names = names or agg.metric_names  # nothing matched (another app's metrics): show them all
    lines = [f"# Aggregate of `{agg.dir}`", "", "mean ± sample std over seeds; n = number of seeds.", ""]
    if len(names) <= max_columns:
        lines.append("| arm | n | " + " | ".join(names) + " |")
        lines.append("|---|---:|" + "---:|" * len(names))
        for a in agg.arms:
            cells = [_fmt(a.metrics.get(m), digits) for m in names]
            lines.append(f"| {a.arm} | {len(a.jobs)} | " + " | ".join(cells) + " |")
    else:
        lines.append("| metric | " + " | ".join(f"{a.arm} (n={len(a.jobs)})" for a in agg.arms) + " |")
        lines.append("|---|" + "---:|" * len(agg.arms))
        for m in names:
            lines.append(f"| {m} | " + " | ".join(_fmt(a.metrics.get(m), digits) for a in agg.arms) + " |")
    lines += ["", "| arm | seeds | jobs |", "|---|---|---|"]
    lines += [f"| {a.arm} | {', '.join(a.seeds)} | {', '.join(a.jobs)} |" for a in agg.arms]
    if agg.missing:
        lines += ["", f"Jobs without metrics (running or failed): {', '.join(agg.missing)}"]
    return "\n".join(lines) + "\n"


def write_csv(agg: Aggregate, path: Path) -> None:
    """Long format: one row per arm × metric."""
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["arm", "metric", "mean", "std", "n", "seeds"])
        for a in agg.arms:
            for m, s in a.metrics.items():
                w.writerow([a.arm, m, repr(s.mean), "" if s.std is None else repr(s.std), s.n, " ".join(a.seeds)])


def run_aggregate(
    dir: str | Path | None = None,
    out_dir: str | Path | None = None,
    metrics: Sequence[str] | None = None,
    table: Sequence[str] | None = None,
    digits: int = 4,
    write_to_dir: bool = True,
) -> Aggregate:
    """Entry point of ``analysis=aggregate``: writes ``aggregate.{md,csv,json}`` and prints the table.

    ``out_dir`` is the analysis run directory (analyze.py passes it); with ``write_to_dir`` the same
    files also go next to the jobs, into the multirun directory itself.
    """
    if dir is None:
        raise ValueError("analysis=aggregate needs dir=MULTIRUN_DIR (the sweep dir of a `train.py -m` run)")
    agg = aggregate(dir, metrics)
    md = to_markdown(agg, digits, table=list(table) if table else None)
    targets = [Path(out_dir)] if out_dir is not None else []
    if write_to_dir or not targets:
        targets.append(Path(dir))
    for out in targets:
        out.mkdir(parents=True, exist_ok=True)
        (out / "aggregate.md").write_text(md)
        write_csv(agg, out / "aggregate.csv")
        (out / "aggregate.json").write_text(json.dumps(agg.to_dict(), indent=2) + "\n")
    print(md)
    print("wrote " + ", ".join(f"{t}/aggregate.{{md,csv,json}}" for t in targets))
    return agg
