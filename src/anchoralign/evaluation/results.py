"""Typed evaluation results: per-episode records, cells, summary, and their files.

`results.json` follows docs/design.md §4: one cell per suite × axis × level. The summary carries
the aggregates each benchmark reports (docs/design.md §7.6):
- `mean_over_cells`: unweighted mean of the cells (LIBERO-PRO "Total"),
- `pooled`: successes / episodes over every perturbed episode (LIBERO-Plus "Total"),
- `per_axis`: pooled success per axis (LIBERO-Plus columns) and `axis_mean` (their unweighted mean),
- `clean`, and per axis `drop` = clean - axis and `retention` = axis / clean when a clean cell exists.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Sequence

CLEAN_AXIS = "clean"


@dataclass
class EpisodeRecord:
    """One rollout. `params` are the perturbation parameters sampled for it (§6: logged per episode)."""

    suite: str
    axis: str
    level: int
    episode: int
    seed: int
    success: bool
    steps: int
    instruction: str = ""
    error: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    alignment: float | None = None  # fraction of queried steps whose diagnostic word matched the action
    wall_s: float = 0.0
    # the env's `progress` at the episode's end, where it has one (tabletop: reached / touched /
    # lifted / wrong_object / regrasped flags and min_target_dist): how far a failing episode got
    progress: dict[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.suite, self.axis, self.level)


@dataclass
class Cell:
    suite: str
    axis: str
    level: int
    success_rate: float
    episodes: int
    alignment: float | None = None
    successes: int = 0
    errors: int = 0
    mean_steps: float = 0.0
    progress: dict[str, float] = field(default_factory=dict)  # per progress key: rate (flags) or mean (numbers)


def progress_rates(records: Sequence[EpisodeRecord]) -> dict[str, float]:
    """Per progress key over the episodes that report it: the fraction where a flag is true, the
    mean of a number."""
    keys = sorted({k for r in records for k in r.progress})
    out = {}
    for k in keys:
        vals = [r.progress[k] for r in records if k in r.progress and r.progress[k] is not None]
        if vals:
            out[k] = float(sum(float(v) for v in vals) / len(vals))
    return out


@dataclass
class Results:
    benchmark: str
    checkpoint: str
    episodes_per_cell: int
    cells: list[Cell]
    summary: dict[str, Any]
    wall_s: float = 0.0
    workers: int = 1

    def cell(self, suite: str, axis: str, level: int) -> Cell:
        for c in self.cells:
            if (c.suite, c.axis, c.level) == (suite, axis, level):
                return c
        raise KeyError(f"no cell suite={suite!r} axis={axis!r} level={level}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "benchmark": self.benchmark,
            "checkpoint": self.checkpoint,
            "episodes_per_cell": self.episodes_per_cell,
            "cells": [asdict(c) for c in self.cells],
            "summary": self.summary,
            "wall_s": round(self.wall_s, 3),
            "workers": self.workers,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Results":
        return cls(
            benchmark=d["benchmark"],
            checkpoint=d["checkpoint"],
            episodes_per_cell=d["episodes_per_cell"],
            cells=[Cell(**c) for c in d["cells"]],
            summary=d["summary"],
            wall_s=d.get("wall_s", 0.0),
            workers=d.get("workers", 1),
        )

    @classmethod
    def load(cls, path: str | Path) -> "Results":
        return cls.from_dict(json.loads(Path(path).read_text()))

    def save(self, out_dir: str | Path, episodes: Sequence[EpisodeRecord] = ()) -> Path:
        """Write results.json, results.md and (when given) episodes.jsonl; returns the directory."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        (out / "results.md").write_text(self.to_markdown())
        if episodes:
            with (out / "episodes.jsonl").open("w") as f:
                for e in episodes:
                    f.write(json.dumps(asdict(e), default=_json_default) + "\n")
        return out

    def to_markdown(self) -> str:
        s = self.summary
        lines = [
            f"# {self.benchmark}",
            "",
            f"- checkpoint: `{self.checkpoint}`",
            f"- episodes per cell: {self.episodes_per_cell}; workers: {self.workers}; wall time: {self.wall_s:.1f} s",
            f"- episodes: {s.get('episodes', 0)}, errors: {s.get('errors', 0)}",
            "",
            "| suite | axis | level | success | episodes | alignment | mean steps | errors |",
            "|---|---|---:|---:|---:|---:|---:|---:|",
        ]
        for c in self.cells:
            al = "-" if c.alignment is None else f"{c.alignment:.3f}"
            lines.append(
                f"| {c.suite} | {c.axis} | {c.level} | {c.success_rate:.3f} | {c.episodes} | {al} "
                f"| {c.mean_steps:.1f} | {c.errors} |"
            )
        keys = sorted({k for c in self.cells for k in c.progress})
        if keys:
            lines += ["", "## How far episodes got (fraction of episodes; distances in m)", "",
                      "| suite | axis | level | " + " | ".join(keys) + " |",
                      "|---|---|---:|" + "---:|" * len(keys)]
            for c in self.cells:
                lines.append(f"| {c.suite} | {c.axis} | {c.level} | " + " | ".join(_fmt(c.progress.get(k)) for k in keys) + " |")
        per_axis = s.get("per_axis", {})
        if per_axis:
            lines += ["", "## Per axis (pooled over suites and levels)", "",
                      "| axis | success | episodes | drop vs clean | retention |", "|---|---:|---:|---:|---:|"]
            for ax, v in per_axis.items():
                drop = s.get("drop", {}).get(ax)
                ret = s.get("retention", {}).get(ax)
                lines.append(
                    f"| {ax} | {v['success_rate']:.3f} | {v['episodes']} | {_fmt(drop)} | {_fmt(ret)} |"
                )
        per_level = s.get("per_level", {})
        if per_level:
            levels = sorted({int(lv) for v in per_level.values() for lv in v})
            lines += ["", "## Per axis and level", "",
                      "| axis | " + " | ".join(f"L{lv}" for lv in levels) + " |",
                      "|---|" + "---:|" * len(levels)]
            for ax, v in per_level.items():
                lines.append(f"| {ax} | " + " | ".join(_fmt(v.get(str(lv))) for lv in levels) + " |")
        lines += ["", "## Summary", ""]
        for k in ("clean", "mean_over_cells", "pooled", "pooled_perturbed", "axis_mean", "robust_avg"):
            if k in s:
                lines.append(f"- {k}: {_fmt(s[k])}")
        return "\n".join(lines) + "\n"


def _fmt(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def _json_default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    return str(o)


def _mean(xs: Sequence[float]) -> float | None:
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return sum(xs) / len(xs) if xs else None


def build_cells(records: Sequence[EpisodeRecord], order: Sequence[tuple[str, str, int]] | None = None) -> list[Cell]:
    """Group episodes into cells, in `order` when given (the benchmark's cell order)."""
    groups: dict[tuple[str, str, int], list[EpisodeRecord]] = {}
    for r in records:
        groups.setdefault(r.key, []).append(r)
    keys = list(order) if order is not None else sorted(groups)
    cells = []
    for k in keys:
        rs = groups.get(k, [])
        n = len(rs)
        succ = sum(r.success for r in rs)
        cells.append(
            Cell(
                suite=k[0],
                axis=k[1],
                level=int(k[2]),
                success_rate=succ / n if n else 0.0,
                episodes=n,
                alignment=_mean([r.alignment for r in rs]),
                successes=succ,
                errors=sum(r.error is not None for r in rs),
                mean_steps=sum(r.steps for r in rs) / n if n else 0.0,
                progress=progress_rates(rs),
            )
        )
    return cells


def summarize(cells: Sequence[Cell]) -> dict[str, Any]:
    """The aggregates of LIBERO-PRO (mean over cells) and LIBERO-Plus (pooled, per axis)."""
    total_eps = sum(c.episodes for c in cells)
    total_succ = sum(c.successes for c in cells)
    pert = [c for c in cells if c.axis != CLEAN_AXIS]
    clean = [c for c in cells if c.axis == CLEAN_AXIS]
    s: dict[str, Any] = {
        "episodes": total_eps,
        "successes": total_succ,
        "errors": sum(c.errors for c in cells),
        "mean_over_cells": _mean([c.success_rate for c in cells if c.episodes]),
        "pooled": total_succ / total_eps if total_eps else None,
    }
    keys = sorted({k for c in cells for k in c.progress})
    if keys:  # episode-weighted over the cells that report each key
        s["progress"] = {k: sum(c.progress[k] * c.episodes for c in cells if k in c.progress)
                         / max(1, sum(c.episodes for c in cells if k in c.progress)) for k in keys}
    if clean:
        ce = sum(c.episodes for c in clean)
        s["clean"] = sum(c.successes for c in clean) / ce if ce else None
    if pert:
        pe = sum(c.episodes for c in pert)
        s["pooled_perturbed"] = sum(c.successes for c in pert) / pe if pe else None
    per_axis: dict[str, dict[str, Any]] = {}
    per_level: dict[str, dict[str, float]] = {}
    for ax in dict.fromkeys(c.axis for c in cells):
        cs = [c for c in cells if c.axis == ax]
        n = sum(c.episodes for c in cs)
        per_axis[ax] = {"success_rate": sum(c.successes for c in cs) / n if n else 0.0, "episodes": n}
        lv: dict[str, list[Cell]] = {}
        for c in cs:
            lv.setdefault(str(c.level), []).append(c)
        per_level[ax] = {
            k: (sum(c.successes for c in v) / max(1, sum(c.episodes for c in v))) for k, v in lv.items()
        }
    s["per_axis"] = per_axis
    s["per_level"] = per_level
    pert_axes = [ax for ax in per_axis if ax != CLEAN_AXIS]
    if pert_axes:
        s["axis_mean"] = _mean([per_axis[ax]["success_rate"] for ax in pert_axes])
        # Third-party LIBERO-Plus "Robust Avg": unweighted mean over the non-language axes.
        non_lang = [ax for ax in pert_axes if not ax.startswith("language")]
        if non_lang and len(non_lang) != len(pert_axes):
            s["robust_avg"] = _mean([per_axis[ax]["success_rate"] for ax in non_lang])
    if s.get("clean") is not None:
        s["drop"] = {ax: s["clean"] - per_axis[ax]["success_rate"] for ax in pert_axes}
        s["retention"] = {
            ax: (per_axis[ax]["success_rate"] / s["clean"] if s["clean"] > 0 else None) for ax in pert_axes
        }
    return s


def make_results(
    benchmark: str,
    checkpoint: str,
    episodes_per_cell: int,
    records: Sequence[EpisodeRecord],
    order: Sequence[tuple[str, str, int]] | None = None,
    wall_s: float = 0.0,
    workers: int = 1,
) -> Results:
    cells = build_cells(records, order)
    return Results(benchmark, checkpoint, episodes_per_cell, cells, summarize(cells), wall_s, workers)
