"""What an analysis returns and how it lands in the run directory.

Every analysis (`conf/analysis/*.yaml` → ``_target_: anchoralign.analysis.<module>.run``) is a
function ``run(cfg, out_dir: Path) -> AnalysisResult``; `run.main` writes the result as
``results.json`` + ``results.md`` + one PNG per figure in the run directory and logs its
scalars, curves and figures to TensorBoard under ``tb/``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np


@dataclass
class AnalysisResult:
    name: str  # the analysis (diagnostic, cka, probes, ...)
    data: dict[str, Any]  # everything, JSON-serialisable
    markdown: str  # the human-readable table(s)
    scalars: dict[str, float] = field(default_factory=dict)  # TensorBoard tag -> value
    curves: dict[str, Sequence[float]] = field(default_factory=dict)  # tag -> values over layers (step = layer 1..L)
    figures: dict[str, Any] = field(default_factory=dict)  # file stem -> matplotlib Figure


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def json_clean(o: Any) -> Any:
    """NaN/inf are not JSON; write them as null (the Markdown says 'undefined')."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: json_clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [json_clean(v) for v in o]
    return o


def write_result(result: AnalysisResult, out_dir: str | Path, tensorboard: bool = True) -> Path:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(json_clean(result.data), indent=2, default=_json_default))
    (out / "results.md").write_text(result.markdown.rstrip() + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for stem, fig in result.figures.items():
        fig.savefig(out / f"{stem}.png", dpi=120, bbox_inches="tight")
    if tensorboard:
        from torch.utils.tensorboard import SummaryWriter

        with SummaryWriter(str(out / "tb")) as w:
            for tag, v in result.scalars.items():
                if v is not None and math.isfinite(float(v)):
                    w.add_scalar(tag, float(v), 0)
            for tag, vals in result.curves.items():
                for i, v in enumerate(vals, start=1):
                    if v is not None and math.isfinite(float(v)):
                        w.add_scalar(tag, float(v), i)
            for stem, fig in result.figures.items():
                w.add_figure(f"{result.name}/{stem}", fig, 0, close=False)
    for fig in result.figures.values():
        plt.close(fig)
    return out


def fmt(x: Any, digits: int = 3, pct: bool = False) -> str:
    """A table cell: 'undefined' for None/NaN, a percentage or a fixed-point number otherwise."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "undefined"
    if isinstance(x, (int, np.integer)) and not pct:
        return str(int(x))
    return f"{100 * float(x):.1f}" if pct else f"{float(x):.{digits}f}"


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def layer_plot(series: dict[str, Sequence[float]], ylabel: str, title: str, ylim: tuple[float, float] | None = None):
    """One line per model over decoder layers 1..L (the paper's per-layer figures)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for label, vals in series.items():
        xs = np.arange(1, len(vals) + 1)
        ax.plot(xs, [np.nan if v is None else v for v in vals], marker="o", label=label)
    ax.set_xlabel("decoder layer")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    if ylim:
        ax.set_ylim(*ylim)
    ax.grid(alpha=0.3)
    if len(series) > 1:
        ax.legend()
    fig.tight_layout()
    return fig
