"""Evaluation: rollouts under perturbations, results tables, plots and videos.

`evaluate(policy, benchmark, episodes, workers, out_dir, logger=None, ...) -> Results` is the entry
point (train.py's eval_at_end and eval.py).
"""

from .results import Cell, EpisodeRecord, Results


def evaluate(*args, **kwargs):
    from .runner import evaluate as _evaluate

    return _evaluate(*args, **kwargs)


__all__ = ["Cell", "EpisodeRecord", "Results", "evaluate"]
