"""Whether a run directory already holds a finished run of this config (so a grid re-run skips it).

Why: `python train.py -m +sweep=paper` is meant to be run again after an interruption and finish
only what is missing. Interrupted runs resume from ``checkpoints/last.ckpt`` (training/resume.py);
this module covers the other half: a job whose ``metrics.json`` is already written is done and is
returned as it is, without building a model. ``metrics.json`` is the last file a run writes, so its
presence (and that it parses) marks a completed run.

Reusing a fixed run directory is only safe if the run there was made by the same config, so every
``metrics.json`` carries two digests of the resolved config (``config_digest``):

- ``train``: what determines the trained weights (data, model, objective, optimiser, trainer, seed);
- ``full``: everything except where files go and how many processes run.

``finished_metrics`` returns the old metrics when ``full`` matches; returns None (run again: training
resumes from last.ckpt at its final step, so only the evaluation is redone) when only ``train``
matches; and refuses when ``train`` differs, because that directory holds another experiment.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

from omegaconf import DictConfig, OmegaConf

METRICS_FILE = "metrics.json"

# Keys that never change a run's results: where files go, whether/what to resume, thread and
# worker counts, progress bars and loggers. `lora_for_finetune` is read only through
# `backbone.lora.enabled`, whose resolved value is in the digest.
_NEVER = ("paths", "ckpt_path", "auto_resume", "skip_if_done", "num_threads", "logger", "lora_for_finetune")
# Keys that change only what is measured after training, not the weights.
_AFTER_TRAINING = ("eval_at_end", "eval", "after_train", "tags", "callbacks")
_NESTED_NEVER = (("eval", "workers"), ("eval", "progress"), ("data", "num_workers"), ("data", "val_num_workers"),
                 # where finished warm-ups are kept (training/warm_start.py): an entry is the same computation
                 ("callbacks", "head_warmup", "store"))
# Nested keys that move a whole key's verdict: `data.benchmark` names only where the run is
# evaluated; the head warm-up (a callback) trains the head before the first step.
_NESTED_AFTER_TRAINING = (("data", "benchmark"),)
_NESTED_TRAINING = (("callbacks", "head_warmup"),)


def _container(cfg: DictConfig | Mapping[str, Any]) -> dict[str, Any]:
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
    return json.loads(json.dumps(dict(cfg), default=str))


def _digest(d: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _drop(d: dict[str, Any], path: tuple[str, ...]) -> None:
    """Remove d[path[0]][path[1]]...; nothing when a level is missing."""
    for k in path[:-1]:
        d = d.get(k) if isinstance(d, dict) else None
    if isinstance(d, dict):
        d.pop(path[-1], None)


def config_digests(cfg: DictConfig | Mapping[str, Any]) -> dict[str, str]:
    """``{"train": ..., "full": ...}``: 16-hex-digit digests of the resolved config (module doc)."""
    d = _container(cfg)
    for k in _NEVER:
        d.pop(k, None)
    for path in _NESTED_NEVER:
        _drop(d, path)
    full = _digest(d)
    train = {k: v for k, v in d.items() if k not in _AFTER_TRAINING}
    for outer, inner in _NESTED_AFTER_TRAINING:
        if isinstance(train.get(outer), dict):
            train[outer] = {k: v for k, v in train[outer].items() if k != inner}
    for outer, inner in _NESTED_TRAINING:
        if isinstance(d.get(outer), dict) and inner in d[outer]:
            train[f"{outer}.{inner}"] = d[outer][inner]
    return {"train": _digest(train), "full": full}


class RunDirConflict(RuntimeError):
    """The run directory holds a finished run of a different training config."""


def finished_metrics(out_dir: str | Path, cfg: DictConfig | Mapping[str, Any]) -> dict[str, Any] | None:
    """The metrics of a finished run of this config in ``out_dir``, or None when it must (re)run."""
    path = Path(out_dir) / METRICS_FILE
    if not path.is_file():
        return None
    try:
        old = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # cut short while being written: not finished
    if not isinstance(old, dict):
        return None
    stored = old.get("config_digest") or {}
    now = config_digests(cfg)
    if stored.get("train") != now["train"]:
        raise RunDirConflict(
            f"{out_dir} already holds a finished run of another training config (digest {stored.get('train')} "
            f"there, {now['train']} now). A grid re-run only skips runs of the same config: give this grid its "
            "own directory (e.g. grid_name=NAME for +sweep=paper, or hydra.sweep.dir=PATH), or delete "
            f"{path} to retrain there.")
    return old if stored.get("full") == now["full"] else None
