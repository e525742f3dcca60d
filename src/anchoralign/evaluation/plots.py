"""Radar plot of per-axis success (LIBERO-Plus style), to PNG and TensorBoard."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .results import CLEAN_AXIS, Results
from .writer import summary_writer


def radar_plot(res: Results, path: str | Path | None = None, logger: Any = None, tag: str = "eval/radar",
               step: int = 0):
    """Axes = the benchmark's perturbation axes (pooled over suites and levels); the clean success
    is drawn as a dashed ring. With fewer than 3 axes (no polygon) it draws bars instead; with no
    axis at all (a clean-only benchmark) it returns None."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    per_axis = res.summary.get("per_axis", {})
    axes = [a for a in per_axis if a != CLEAN_AXIS]
    if not axes:
        return None
    vals = [per_axis[a]["success_rate"] for a in axes]
    clean = res.summary.get("clean")
    if len(axes) < 3:
        fig, ax = plt.subplots(figsize=(4, 3.5))
        ax.bar(axes, vals, color="tab:blue")
        if clean is not None:
            ax.axhline(clean, color="k", ls="--", lw=1, label=f"clean {clean:.2f}")
            ax.legend(fontsize=7)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel("success")
        ax.set_title(f"{res.benchmark}: success per axis", fontsize=10)
        return _finish(fig, path, logger, tag, step)
    ang = np.linspace(0, 2 * np.pi, len(axes), endpoint=False)
    fig = plt.figure(figsize=(5, 5))
    ax = fig.add_subplot(111, polar=True)
    ax.plot(np.r_[ang, ang[:1]], np.r_[vals, vals[:1]], "o-", lw=2, label=res.checkpoint[-40:])
    ax.fill(np.r_[ang, ang[:1]], np.r_[vals, vals[:1]], alpha=0.2)
    if clean is not None:
        t = np.linspace(0, 2 * np.pi, 100)
        ax.plot(t, np.full_like(t, clean), "k--", lw=1, label=f"clean {clean:.2f}")
    ax.set_xticks(ang)
    ax.set_xticklabels(axes, fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_title(f"{res.benchmark}: success per axis", fontsize=10)
    ax.legend(loc="lower right", bbox_to_anchor=(1.15, -0.1), fontsize=7)
    return _finish(fig, path, logger, tag, step)


def _finish(fig, path, logger, tag, step):
    import matplotlib.pyplot as plt

    fig.tight_layout()
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=100)
    w = summary_writer(logger)
    if w is not None:
        w.add_figure(tag, fig, step)
    plt.close(fig)
    return fig
