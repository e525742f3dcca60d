"""Finetune a VLA policy: data -> policy -> Lightning fit -> export -> evaluation -> metrics.json.

Run directory (Hydra's output dir): `.hydra/`, `checkpoints/` (`last.ckpt` + periodic),
`tb/` (TensorBoard), `export/`, `eval/<benchmark>/results.{json,md}`, `metrics.json`.

The evaluation after training and the `after_train` jobs are named by `_target_` in the config
(train.yaml's `eval` node: evaluation/after_training.py) and called with the finished run: they live
on floors above training (docs/design.md §1), which training does not import.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import lightning as pl
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from anchoralign.data.normalize import NormStats
from anchoralign.models.policy import VLAPolicy, build_policy
from anchoralign.paths import run_dir
from anchoralign import holds
from anchoralign.training.export import export_policy
from anchoralign.training.head_warmup import warmup_seconds, warmup_stage_seconds
from anchoralign.training.module import AnchorAlignModule, ObjectiveConfig, OptimConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainedRun:
    """What a job after training gets: the trained policy in memory and where the run's files are."""

    policy: VLAPolicy
    norm_stats: NormStats
    meta: dict[str, Any]  # what a rollout needs to rebuild the inputs (cameras, image size, crop)
    export_dir: Path
    out_dir: Path
    logger: Any | None  # the run's first logger (TensorBoard by default), or None
    global_step: int


HOLD_FILE = ".running"  # in a grid job's directory while a process runs it (anchoralign/holds.py)


def build_evaluator(cfg: DictConfig) -> Any | None:
    """The evaluation after training (train.yaml's `eval` node), built before anything is trained so a
    bad benchmark or a missing simulator package fails in seconds; None when there is none to run."""
    if not cfg.get("eval_at_end", False):
        return None
    ev = cfg.get("eval")
    if ev is None or ev.get("benchmark") is None:
        log.info("eval_at_end: eval.benchmark is null (it follows data.benchmark: the data belongs to no world this "
                 "package rolls out in), so there is no evaluation after training; set eval.benchmark=NAME "
                 "(conf/benchmark/) to evaluate on one, or eval_at_end=false to silence this")
        return None
    if "_target_" not in ev:
        raise ValueError("eval_at_end=true but the `eval` node has no _target_ (train.yaml sets "
                         "anchoralign.evaluation.after_training.EvaluateAfterTraining); restore it or set eval_at_end=false")
    try:
        return instantiate(ev, _convert_="all")
    except Exception as e:  # Hydra wraps the job's own error (unknown benchmark, simulator package missing)
        cause = e.__cause__ or e
        raise ValueError(f"the evaluation after training (eval.benchmark={ev.get('benchmark')}) cannot run: {cause}. "
                         "Fix that, choose another eval.benchmark, or train without it: eval_at_end=false") from e


def instantiate_named(node: DictConfig | None) -> list:
    """A dict of named `_target_` nodes (callbacks, loggers) -> instances; null entries are skipped."""
    out = []
    if not node:
        return out
    for name, sub in node.items():
        if isinstance(sub, DictConfig) and "_target_" in sub:
            out.append(instantiate(sub))
    return out


def run_meta(datamodule, batch_images: torch.Tensor) -> dict:
    aug = getattr(datamodule, "augment", None)
    cams = tuple(getattr(getattr(datamodule, "source", None), "camera_names", ()) or ())
    return {
        "cameras": list(cams),
        "image_size": int(batch_images.shape[-1]),
        "crop_area": float(aug.crop_area) if aug is not None and getattr(aug, "crop_area", 1.0) < 1 else None,
    }


def _final_scalars(trainer: pl.Trainer) -> dict[str, float]:
    out = {}
    for k, v in trainer.callback_metrics.items():
        try:
            f = float(v)
        except (TypeError, ValueError):
            continue
        if math.isfinite(f):
            out[k] = f
    return out


def run_policy(cfg: DictConfig) -> dict[str, Any]:
    t_start = time.perf_counter()
    out_dir = run_dir(cfg, ".").resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    from anchoralign.training.completion import finished_metrics

    hold = None
    if cfg.get("skip_if_done", False):  # a grid re-run (sweeps/paper.yaml): finished jobs are not redone
        done = finished_metrics(out_dir, cfg)
        if done is not None:
            log.info("%s already holds a finished run of this config (metrics.json); skipping it", out_dir)
            return done
        if _global_rank() == 0:  # another copy of the grid command runs this job now: leave it to that one
            hold = out_dir / HOLD_FILE
            holder = holds.acquire(hold)
            if holder is not None:
                log.info("%s is being run by %s; skipping it (that process finishes it)", out_dir, holds.describe(holder))
                return {"held_by": holder}
    try:
        return _train_and_evaluate(cfg, out_dir, t_start)
    finally:
        if hold is not None:
            holds.release(hold)


def _global_rank() -> int:
    """This process's rank in a multi-process job before Lightning has set one up (0 when alone)."""
    import os

    for var in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        if os.environ.get(var, "").isdigit():
            return int(os.environ[var])
    return 0


def _train_and_evaluate(cfg: DictConfig, out_dir: Path, t_start: float) -> dict[str, Any]:
    from anchoralign.training.completion import config_digests

    if cfg.get("num_threads"):
        torch.set_num_threads(int(cfg.num_threads))
    pl.seed_everything(int(cfg.get("seed", 0)), workers=True)
    evaluator = build_evaluator(cfg)
    resolved = OmegaConf.to_container(cfg, resolve=True)

    # --- data (collected on first use) ---------------------------------------------------
    t0 = time.perf_counter()
    datamodule = instantiate(cfg.data)
    datamodule.prepare_data()  # collects the embedded demos when the dataset is absent
    t_collect = time.perf_counter() - t0
    datamodule.setup("fit")
    t_data = time.perf_counter() - t0 - t_collect
    sample = datamodule.train_set[0]

    # --- model -----------------------------------------------------------------------------
    if cfg.get("task", "policy") == "cnn_policy":
        policy, module, what = build_cnn_module(cfg, datamodule, sample, resolved)
    else:
        policy, module, what = build_vla_module(cfg, datamodule, sample, resolved)
    n_train = sum(p.numel() for p in policy.trainable_parameters())
    n_total = sum(p.numel() for p in policy.parameters())
    log.info("policy: %.2fM parameters, %.2fM trainable; %s", n_total / 1e6, n_train / 1e6, what)

    # --- fit ------------------------------------------------------------------------------
    callbacks = instantiate_named(cfg.get("callbacks"))
    loggers = instantiate_named(cfg.get("logger"))
    # the step this process starts training from (a resumed run: its checkpoint's), so that metrics.json can say
    # how many steps the train stage's seconds bought (the report's cost per step)
    first_step: list[int] = []
    at_start = pl.pytorch.callbacks.LambdaCallback(on_train_start=lambda tr, _: first_step.append(int(tr.global_step)))
    trainer: pl.Trainer = instantiate(cfg.trainer, callbacks=[*callbacks, at_start], logger=loggers or False)
    from anchoralign.training.resume import resolve_ckpt_path

    ckpt_path = resolve_ckpt_path(cfg)
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path)
    t_train = time.perf_counter() - t0
    losses = _final_scalars(trainer)
    # last.ckpt = the final state (ModelCheckpoint writes it only on its periodic saves), optimiser and loops
    # included so that it resumes (weights_only=False said outright: Lightning logs its default otherwise).
    ckpt_cbs = [c for c in callbacks if isinstance(c, pl.pytorch.callbacks.ModelCheckpoint) and c.dirpath]
    if ckpt_cbs:
        trainer.save_checkpoint(str(Path(ckpt_cbs[0].dirpath) / "last.ckpt"), weights_only=False)

    # --- export ---------------------------------------------------------------------------
    # the fitted FAST tokenizer (a resumed run: the checkpoint's) goes beside the weights, export/fast_tokenizer/
    fast = getattr(module, "fast_tokenizer", None)
    extras = {"fast_tokenizer": fast} if fast is not None else None
    export_dir = export_policy(policy, out_dir / "export", resolved, datamodule.norm_stats, module.meta, components=extras)

    metrics: dict[str, Any] = {
        "task": str(cfg.get("task", "policy")),
        "experiment": list(cfg.get("tags") or []),
        "global_step": int(trainer.global_step),
        # steps this process trained: global_step less the resumed checkpoint's (0: it resumed at its last step)
        "steps_trained": int(trainer.global_step) - (first_step[0] if first_step else int(trainer.global_step)),
        "final": losses,
        "params": {"total": n_total, "trainable": n_train},
        "time_s": {"collect": round(t_collect, 1), "data": round(t_data, 1), "train": round(t_train, 1)},
        "export_dir": str(export_dir),
        "checkpoint": str(Path(ckpt_cbs[0].dirpath) / "last.ckpt") if ckpt_cbs else None,
        "config_digest": config_digests(cfg),  # lets a re-run recognise this finished run (training/completion.py)
    }

    for cb in callbacks:  # callbacks that keep a curve (VQARetention) put it into metrics.json
        if callable(getattr(cb, "metrics", None)):
            metrics.update(cb.metrics())

    # --- evaluation -----------------------------------------------------------------------
    if evaluator is not None:
        t0 = time.perf_counter()
        run = TrainedRun(policy=policy, norm_stats=module.norm_stats, meta=module.meta, export_dir=export_dir,
                         out_dir=out_dir, logger=loggers[0] if loggers else None, global_step=int(trainer.global_step))
        metrics["eval"] = evaluator(run)
        metrics["time_s"]["eval"] = round(time.perf_counter() - t0, 1)
    # --- after-training jobs: named `_target_` nodes (e.g. the paper grid's suites and analyses,
    # sweeps/paper.yaml), each called with the run's paths; its returned dict goes into metrics.json.
    for name, node in (cfg.get("after_train") or {}).items():
        if isinstance(node, DictConfig) and "_target_" in node:
            t0 = time.perf_counter()
            metrics[str(name)] = instantiate(node, run_dir=str(out_dir), export_dir=str(export_dir),
                                             seed=int(cfg.get("seed", 0)), _convert_="all")
            metrics["time_s"][str(name)] = round(time.perf_counter() - t0, 1)
    metrics["time_s"]["total"] = round(time.perf_counter() - t_start, 1)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2, default=str))
    log.info("metrics: %s", json.dumps({k: metrics[k] for k in ("final", "time_s")}, default=str))
    # where the time went (collection happens only when the dataset was absent)
    other = metrics["time_s"]["total"] - sum(v for k, v in metrics["time_s"].items() if k != "total")
    log.info("time: " + ", ".join(f"{k} {v:.0f} s" for k, v in metrics["time_s"].items() if k != "total")
             + f", other {other:.0f} s (model build, export), total {metrics['time_s']['total']:.0f} s")
    warm = warmup_time_line(metrics.get("head_warmup") or {}, metrics["time_s"]["train"])
    if warm:
        log.info("time in train: %s", warm)
    if "eval" in metrics:
        log.info("evaluation: %s", json.dumps(metrics["eval"], default=str))
    return metrics


def build_vla_module(cfg: DictConfig, datamodule, sample, resolved: dict) -> tuple[VLAPolicy, AnchorAlignModule, str]:
    """The VLA policy (conf/backbone, action_head, vla_policy), its module (objective, optim, co-training) and
    a line saying what was built, for the log."""
    policy = build_policy(cfg)
    K_data = int(sample.actions.shape[0])
    if policy.chunk_size != K_data:
        raise ValueError(f"the data yields chunks of K={K_data} but the action head predicts K={policy.chunk_size}: "
                         "set action_head.chunk_size and data.chunk_size to the same value")
    if sample.images.shape[0] != policy.backbone.num_cameras:
        raise ValueError(f"the data has {sample.images.shape[0]} cameras, the backbone expects {policy.backbone.num_cameras}")
    objective = ObjectiveConfig(**OmegaConf.to_container(cfg.objective, resolve=True), ablation=str(cfg.ablation.name))
    optim = OptimConfig(**OmegaConf.to_container(cfg.optim, resolve=True))
    meta = {**run_meta(datamodule, sample.images), "label_space": objective.label_space}
    from anchoralign.training.cotrain import build_cotrain, fit_fast_tokenizer

    # the co-training arms' inputs, built (and checked) before any training step
    cotrain = build_cotrain(cfg, policy.backbone.num_cameras, int(sample.images.shape[-1]))
    fast_tokenizer = fit_fast_tokenizer(cfg, datamodule)
    module = AnchorAlignModule(policy, objective, optim, norm_stats=datamodule.norm_stats, config=resolved, meta=meta,
                               cotrain=cotrain, fast_tokenizer=fast_tokenizer)
    return policy, module, f"{policy.finetune}; head {type(policy.action_head).__name__}; objective {objective}"


def build_cnn_module(cfg: DictConfig, datamodule, sample, resolved: dict):
    """The no-VLM baseline (`+experiment=cnn_baseline`): `cnn_policy` sized to the data (chunk, cameras,
    image size) with the training episodes' instruction words as its vocabulary; as build_vla_module."""
    from anchoralign.models.cnn_policy import FiLMCNNPolicy, build_vocabulary
    from anchoralign.training.cnn_module import CNNPolicyModule

    instructions = [datamodule.source.instruction(e) for e in datamodule.train_episodes]
    config = instantiate(cfg.cnn_policy, _convert_="all", chunk_size=int(sample.actions.shape[0]),
                         num_cameras=int(sample.images.shape[0]), image_size=int(sample.images.shape[-1]),
                         vocabulary=build_vocabulary(instructions), proprio_dim=int(sample.proprio.shape[-1]),
                         action_dim=int(sample.actions.shape[-1]))
    policy = FiLMCNNPolicy(config)
    optim = OptimConfig(**OmegaConf.to_container(cfg.optim, resolve=True))
    meta = {**run_meta(datamodule, sample.images), "label_space": "raw"}
    module = CNNPolicyModule(policy, optim, norm_stats=datamodule.norm_stats, config=resolved, meta=meta)
    return policy, module, f"FiLM CNN (no VLM), {config.pool} pool, {len(config.vocabulary)}-word vocabulary"


def warmup_time_line(warm: dict[str, Any], train_s: float) -> str:
    """Where the train stage's seconds went, from the head warm-up's record (HeadWarmup.result); '' without one."""
    spent = warmup_seconds(warm)
    if "store_load_s" in warm:
        return f"warm-up loaded from the store in {spent:.0f} s, finetuning {train_s - spent:.0f} s"
    done = warmup_stage_seconds(warm)
    if not done:
        return ""
    return (f"warm-up {spent:.0f} s (" + ", ".join(f"{name} {v:.0f} s" for name, v in done)
            + f"), finetuning and the rest {train_s - spent:.0f} s")
