"""The TensorBoard writer behind a logger: one helper for the runner, the plots and the videos.

It lives apart from `runner.py` so that `plots.py` and `video.py`, which the runner imports,
need nothing back from it.
"""

from __future__ import annotations

from typing import Any


def summary_writer(logger: Any):
    """A SummaryWriter from a Lightning logger or a writer itself; None when there is neither."""
    if logger is None:
        return None
    exp = getattr(logger, "experiment", None)
    return exp if exp is not None and hasattr(exp, "add_scalar") else (logger if hasattr(logger, "add_scalar") else None)
