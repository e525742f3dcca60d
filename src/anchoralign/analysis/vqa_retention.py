"""VQA retention during finetuning (paper Fig. "Visual reasoning accuracy during finetuning").

A Lightning callback that scores the policy's backbone on the held-out VQA split before
training (step 0: the pretrained accuracy, the upper bound) and every `every_n_steps`
optimiser steps, logs ``val/vqa_accuracy`` (and ``val/vqa_retention`` = accuracy / step-0
accuracy) to the trainer's loggers, and keeps the curve in ``callback.history`` so the
training entry point can write it into ``metrics.json`` (``callback.metrics()``). The
history is part of the callback's checkpoint state, so a resumed run keeps its curve.

The scorer is any ``callable(backbone) -> accuracy`` (a float, a dict with ``accuracy``, or an
object with ``.accuracy``); by default ``anchoralign.data.vqa_scoring.score_vqa`` (what
``eval.py benchmark=vqa`` reports) with ``scorer_kwargs``: ``corpus`` (default ``data/vqa``),
``split`` (``heldout``), ``max_items`` (a question limit keeps each scoring short), ``batch_size``.

Enable it in training with the callbacks dict, e.g.
``python train.py +callbacks.vqa_retention._target_=anchoralign.analysis.vqa_retention.VQARetention``
or a node in ``conf/callbacks/*.yaml``; ``train.py`` puts ``callback.metrics()`` into metrics.json.
"""

from __future__ import annotations

import logging
from typing import Any, Callable

import lightning.pytorch as pl
import torch

log = logging.getLogger(__name__)


def _accuracy_of(result: Any) -> float:
    if isinstance(result, (int, float)):
        return float(result)
    if isinstance(result, dict) and "accuracy" in result:
        return float(result["accuracy"])
    for attr in ("accuracy", "overall"):
        if hasattr(result, attr):
            return float(getattr(result, attr))
    summary = getattr(result, "summary", None)
    if isinstance(summary, dict) and "accuracy" in summary:
        return float(summary["accuracy"])
    raise TypeError(f"the VQA scorer returned {type(result).__name__}; expected a float, a dict with 'accuracy' "
                    "or an object with an .accuracy attribute")


def _resolve(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        if not hasattr(obj, part):
            raise AttributeError(
                f"VQARetention: the LightningModule has no '{dotted}' ('{part}' missing); "
                "set callbacks.vqa_retention.backbone_attr to the attribute path of the policy's backbone")
        obj = getattr(obj, part)
    return obj


def default_scorer(corpus: Any = "data/vqa", split: str = "heldout", generate_scenes: int = 0,
                   generate_image_size: int = 128, generate_seed: int = 1, **kwargs) -> Callable[[Any], Any]:
    """`score_vqa` on one split; the corpus is opened once, before the first training step.

    A missing corpus folder fails with the command that builds it, unless `generate_scenes` > 0:
    then a corpus of that many scenes is rendered into it first, at `generate_image_size`, from
    `generate_seed` (not pretraining's corpus seed 0, whose scenes the shipped VLM trained on) (the default
    run does this, so that `make train` on a fresh machine needs no separate VQA collection)."""
    from pathlib import Path

    from anchoralign.data.vqa import collect_vqa, open_corpus
    from anchoralign.data.vqa_scoring import score_vqa

    if isinstance(corpus, (str, Path)) and int(generate_scenes) > 0 and not Path(corpus).exists():
        log.info("VQA corpus %s is missing: rendering %d scenes for the retention curve", corpus, int(generate_scenes))
        collect_vqa(n_scenes=int(generate_scenes), out=corpus, image_size=int(generate_image_size),
                    seed=int(generate_seed), progress=False)
    data = open_corpus(corpus, split)
    kwargs.setdefault("progress", False)
    return lambda backbone: score_vqa(backbone, data, split=split, **kwargs)


class VQARetention(pl.Callback):
    def __init__(self, every_n_steps: int = 100, scorer: Callable[[Any], Any] | None = None,
                 scorer_kwargs: dict | None = None, backbone_attr: str = "policy.backbone",
                 at_start: bool = True, at_end: bool = True):
        if int(every_n_steps) < 1:
            raise ValueError(f"VQARetention.every_n_steps must be >= 1 (got {every_n_steps})")
        self.every_n_steps = int(every_n_steps)
        self._scorer = scorer
        self.scorer_kwargs = dict(scorer_kwargs or {})
        self.backbone_attr = backbone_attr
        self.at_start, self.at_end = bool(at_start), bool(at_end)
        self.history: list[dict[str, float]] = []

    # ------------------------------------------------------------------ scoring
    @property
    def scorer(self) -> Callable[[Any], Any]:
        if self._scorer is None:
            self._scorer = default_scorer(**self.scorer_kwargs)
        return self._scorer

    def _score(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        step = int(trainer.global_step)
        if self.history and self.history[-1]["step"] == step:
            return  # already scored at this step (e.g. the end coincides with a period)
        if trainer.global_rank != 0:
            return
        backbone = _resolve(pl_module, self.backbone_attr)
        was_training = backbone.training
        backbone.eval()
        try:
            with torch.no_grad():
                acc = _accuracy_of(self.scorer(backbone))
        finally:
            backbone.train(was_training)
        base = self.history[0]["accuracy"] if self.history else acc
        entry = {"step": step, "accuracy": acc, "retention": acc / base if base > 0 else float("nan")}
        self.history.append(entry)
        for logger in trainer.loggers:
            logger.log_metrics({"val/vqa_accuracy": acc, "val/vqa_retention": entry["retention"]}, step=step)
        log.info("VQA accuracy at step %d: %.4f (retention %.3f)", step, acc, entry["retention"])

    # ------------------------------------------------------------------ hooks
    def on_train_start(self, trainer, pl_module) -> None:
        if self.at_start and not self.history:
            self._score(trainer, pl_module)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = int(trainer.global_step)
        if step > 0 and step % self.every_n_steps == 0:
            self._score(trainer, pl_module)

    def on_train_end(self, trainer, pl_module) -> None:
        if self.at_end:
            self._score(trainer, pl_module)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        return {"history": list(self.history)}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.history = list(state_dict.get("history", []))

    def metrics(self) -> dict[str, Any]:
        """For metrics.json: the curve, and the final accuracy and retention."""
        if not self.history:
            return {}
        return {"vqa_curve": list(self.history), "vqa_accuracy_start": self.history[0]["accuracy"],
                "vqa_accuracy_final": self.history[-1]["accuracy"], "vqa_retention_final": self.history[-1]["retention"]}


# ----------------------------------------------------------------------------- analyze.py analysis=vqa_retention

def run_checkpoints(run: str) -> list[tuple[int, str]]:
    """(global step, path) of every checkpoint of a run directory (or of one .ckpt), oldest first;
    `last.ckpt` counts only when its step is not already a periodic checkpoint's."""
    from pathlib import Path

    from anchoralign.models.artefact import checkpoint_step

    p = Path(run).expanduser()
    files = [p] if p.is_file() else sorted((p / "checkpoints").glob("*.ckpt")) if (p / "checkpoints").is_dir() else []
    if not files:
        raise FileNotFoundError(f"{run}: no checkpoints (expected a .ckpt or a run directory with checkpoints/*.ckpt)")
    steps: dict[int, str] = {}
    for f in files:
        step = checkpoint_step(f)  # weights-only unpickling: a checkpoint cannot run code here
        if step not in steps or f.name != "last.ckpt":
            steps[step] = str(f)
    return sorted(steps.items())


def run(out_dir, ckpt, device: str = "cpu", corpus: str = "data/vqa", split: str = "heldout",
        max_items: int | None = 300, batch_size: int = 64, include_pretrained: bool = True,
        name: str = "vqa_retention", **_):
    """The retention curve after the fact: VQA accuracy of every periodic checkpoint of each run
    (`ckpt` = a run directory, or a {name: run_dir} mapping), with the pretrained VLM at step 0."""
    import math

    from anchoralign.analysis.loading import load_model, model_specs
    from anchoralign.analysis.report import AnalysisResult, fmt, markdown_table

    from anchoralign.data.vqa import open_corpus
    from anchoralign.data.vqa_scoring import score_vqa

    data = open_corpus(corpus, split)
    score = lambda bb: _accuracy_of(score_vqa(bb.eval(), data, split=split, batch_size=batch_size,  # noqa: E731
                                                  max_items=max_items, progress=False))
    curves: dict[str, list[dict]] = {}
    pretrained_acc = None
    for run_name, run_dir in model_specs(ckpt):
        pts = []
        for step, path in run_checkpoints(run_dir):
            m = load_model(run_name, path, device)
            if include_pretrained and pretrained_acc is None and m.pretrained_backbone is not None:
                with torch.no_grad():
                    pretrained_acc = score(m.pretrained_backbone())
            with torch.no_grad():
                pts.append({"step": step, "accuracy": score(m.backbone), "checkpoint": path})
            del m
        curves[run_name] = pts
    base = pretrained_acc
    for pts in curves.values():
        for p_ in pts:
            p_["retention"] = p_["accuracy"] / base if base else float("nan")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for k, pts in curves.items():
        xs = ([0] if base is not None else []) + [p_["step"] for p_ in pts]
        ys = ([base] if base is not None else []) + [p_["accuracy"] for p_ in pts]
        ax.plot(xs, ys, marker="o", label=k)
    if base is not None:
        ax.axhline(base, ls="--", color="gray", label="pretrained VLM")
    ax.set_xlabel("finetuning step")
    ax.set_ylabel(f"VQA accuracy ({split})")
    ax.set_ylim(0, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    rows = [[k, str(p_["step"]), fmt(p_["accuracy"], pct=True), fmt(p_["retention"], pct=True)]
            for k, pts in curves.items() for p_ in pts]
    md = (f"# VQA retention over finetuning ({split} split, {max_items or 'all'} questions)\n\n"
          f"Pretrained VLM: {fmt(base, pct=True)}%.\n\n"
          + markdown_table(["run", "step", "VQA accuracy (%)", "retention (% of pretrained)"], rows))
    scalars = {f"vqa/{k}/final_accuracy": pts[-1]["accuracy"] for k, pts in curves.items() if pts}
    scalars.update({f"vqa/{k}/final_retention": pts[-1]["retention"] for k, pts in curves.items()
                    if pts and not math.isnan(pts[-1]["retention"])})
    return AnalysisResult(name=name, data={"analysis": name, "split": split, "max_items": max_items,
                                           "pretrained_accuracy": base, "runs": curves},
                          markdown=md, scalars=scalars, figures={"vqa_retention": fig})
