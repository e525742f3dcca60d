"""The LightningModule: policy + frozen anchor + composed loss terms.

    L = L_action + λ_anchor · L_anchor + λ_align · L_align           (paper eq. 1)
        [+ λ_vqa · L_vqa + λ_fast · L_FAST]                           (the co-training baselines)

L_vqa (`+experiment=cotrain`): each training step draws a VQA batch (`CotrainVQA`) and adds the
backbone's answer cross-entropy through the LM head. L_FAST (`+experiment=cotrain_ki`): the chunk's
FAST tokens (data/fast_tokenizer.py) predicted through the LM head in the policy's own pass, while
the action head reads the backbone through a stop-gradient (models/policy.py).

Every term is logged separately (`train/loss_action`, `train/loss_anchor`, `train/loss_align`,
`train/loss`) with the align accuracy and the labelled fraction; the same under `val/`. A term
whose weight is 0 is still *measured* where it is cheap (align: a free read of the logits; it
shows how aligned a BC policy is) but builds no teacher pass (anchor) and adds nothing to L.
The checkpoint carries the normalisation stats and the resolved config (`anchoralign` key), so
a `.ckpt` alone is enough to act in an env.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import lightning as pl
import torch

import numpy as np

from anchoralign.data.fast_tokenizer import FastTokenizer
from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import Batch
from anchoralign.data.vqa_cotrain import CotrainVQASource
from anchoralign.models.artefact import CKPT_KEY
from anchoralign.models.policy import VLAPolicy
from anchoralign.objectives.action_tokens import action_token_loss, token_targets
from anchoralign.objectives.align import AlignObjective
from anchoralign.objectives.anchor import ANCHOR_INPUTS, REDUCTIONS, AnchorTeacher, anchor_loss, resolve_layers
from anchoralign.objectives.labels import check_tau

# Direction labels are computed on the chunk's translation in `label_space`:
# - raw: the dataset's own action units (OSC deltas in [-1, 1], as LIBERO's), recovered from the
#   normalised targets with the run's NormStats. Zero motion stays zero, so tau=0.15 filters
#   stationary chunks. The default: q01/q99 bounds are asymmetric on the embedded data (dx in
#   [-0.7, 1.0]), where a standing arm normalises to dx = -0.18 and would be labelled "backward"
#   (measured: 17% of chunks "backward" vs 2% in raw units, ignored share 2% vs 10%).
# - normalized: the [-1, 1] targets the head regresses (docs/design.md §4's wording; equal to raw up to
#   a scale when the bounds are symmetric, as on LIBERO).
LABEL_SPACES = ("raw", "normalized")


@dataclass
class ObjectiveConfig:
    lambda_anchor: float = 0.1
    lambda_align: float = 0.02
    tau: float = 0.15
    anchor_layers: Any = "all"  # "all" or a list of decoder-layer indices
    anchor_reduction: str = "mean"  # see objectives/anchor.py
    anchor_input: str = "teacher_towers"
    label_space: str = "raw"  # raw | normalized: where the direction labels (and tau) are computed
    ablation: str = "none"
    lambda_vqa: float = 0.0  # co-training: VQA answer cross-entropy (needs a `cotrain` corpus)
    lambda_fast: float = 0.0  # Knowledge Insulation: FAST-token cross-entropy (needs policy.action_tokens)

    def __post_init__(self):
        for name in ("lambda_anchor", "lambda_align", "lambda_vqa", "lambda_fast"):
            v = float(getattr(self, name))
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"objective.{name} must be a finite number >= 0 (got {v}); 0 switches the term off")
            setattr(self, name, v)
        self.tau = check_tau(self.tau)
        if self.anchor_reduction not in REDUCTIONS:
            raise ValueError(f"objective.anchor_reduction must be one of {REDUCTIONS}, got '{self.anchor_reduction}'")
        if self.label_space not in LABEL_SPACES:
            raise ValueError(f"objective.label_space must be one of {LABEL_SPACES}, got '{self.label_space}'")
        if self.anchor_input not in ANCHOR_INPUTS:
            raise ValueError(f"objective.anchor_input must be one of {ANCHOR_INPUTS}, got '{self.anchor_input}'")


@dataclass
class OptimConfig:
    lr: float = 2e-4  # VLA-Adapter: AdamW 2e-4, effectively constant
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = 0
    schedule: str = "constant"  # constant | cosine (to min_lr_ratio·lr at max_steps)
    min_lr_ratio: float = 0.1
    head_lr_scale: float = 1.0  # lr multiplier for the new modules (head, queries, proprio, W_proj); VLA-Adapter: 1
    grad_clip: float | None = None  # handled by the Trainer (gradient_clip_val)

    def __post_init__(self):
        if not self.lr > 0:
            raise ValueError(f"optim.lr must be > 0, got {self.lr}")
        if not self.head_lr_scale > 0:
            raise ValueError(f"optim.head_lr_scale must be > 0, got {self.head_lr_scale}")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"optim.schedule must be constant or cosine, got '{self.schedule}'")
        self.betas = tuple(float(b) for b in self.betas)


def lr_schedule(optimizer: torch.optim.Optimizer, o: OptimConfig, max_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """transformers' warmup + constant / cosine-to-`min_lr_ratio` schedules, stepped once per optimizer step.

    Warmup ramps linearly from 0 (step 0) to the full lr at `warmup_steps` (transformers' convention;
    the hand-written ramp this replaced was one step ahead: (step + 1) / warmup). After warmup the
    numbers are the old ones: constant 1, or min_lr_ratio + (1 - min_lr_ratio) * (1 + cos(pi p)) / 2 with
    p = (step - warmup) / (max_steps - warmup). A cosine needs a horizon past the warmup (the Trainer's
    max_steps); without one it stays constant after warmup, as before.
    """
    from transformers import get_scheduler

    warm = max(0, int(o.warmup_steps))
    if o.schedule == "cosine" and max_steps > warm:
        return get_scheduler("cosine_with_min_lr", optimizer, num_warmup_steps=warm, num_training_steps=max_steps,
                             scheduler_specific_kwargs={"min_lr_rate": float(o.min_lr_ratio)})
    return get_scheduler("constant_with_warmup", optimizer, num_warmup_steps=warm)


def trainer_max_steps(module: pl.LightningModule) -> int:
    """The attached Trainer's max_steps (the cosine schedule's horizon); -1 without a Trainer or a bound."""
    return int(getattr(module.trainer, "max_steps", -1) or -1) if module._trainer is not None else -1


def run_norm_stats(module: pl.LightningModule) -> NormStats | None:
    """A module's own normalisation stats, else its trainer's datamodule's (after its setup)."""
    stats = getattr(module, "norm_stats", None)
    if stats is None and module._trainer is not None and getattr(module.trainer, "datamodule", None) is not None:
        stats = getattr(module.trainer.datamodule, "norm_stats", None)
    return stats


@dataclass
class CotrainVQA:
    """The VQA side of co-training: where items come from and how many join each robot batch."""

    source: CotrainVQASource
    batch_size: int = 16  # the paper's VQA batch (robot batch 32)
    seed: int = 0

    def __post_init__(self):
        if int(self.batch_size) < 1:
            raise ValueError(f"cotrain.batch_size must be >= 1, got {self.batch_size}")

    def batch_at(self, step: int, rank: int = 0):
        # Seeded by the step, so a resumed run draws the same VQA batches as an uninterrupted one; and by
        # the rank, so DDP ranks draw different items (as their robot batches differ).
        return self.source.sample(self.batch_size, np.random.default_rng([int(self.seed), int(step), int(rank)]))


class AnchorAlignModule(pl.LightningModule):
    def __init__(self, policy: VLAPolicy, objective: ObjectiveConfig, optim: OptimConfig,
                 norm_stats: NormStats | None = None, config: dict | None = None, meta: dict | None = None,
                 cotrain: CotrainVQA | None = None, fast_tokenizer: FastTokenizer | None = None):
        super().__init__()
        self.policy = policy
        self.objective = objective
        self.optim_cfg = optim
        self.norm_stats = norm_stats
        if norm_stats is not None:  # a relative answer reading un-normalises with them (else setup() sets them)
            policy.set_proprio_bounds(norm_stats.proprio_q01, norm_stats.proprio_q99)
        self.run_config = config or {}
        self.meta = dict(meta or {})  # what a rollout needs to rebuild the inputs: cameras, image size, crop
        # [episodes, 5] the locator's answer on each train/val episode's first frame, which a policy
        # with locator.read_at=first acts on for all of that episode's frames (set by the head warm-up,
        # else computed at fit start; saved in checkpoints)
        self.episode_grounding: torch.Tensor | None = None
        self.anchor_layers = resolve_layers(objective.anchor_layers, int(policy.backbone.num_layers))
        self.anchor: AnchorTeacher | None = None
        if objective.lambda_anchor > 0:
            if policy.finetune == "frozen":
                raise ValueError("objective.lambda_anchor > 0 with policy.finetune=frozen: a frozen backbone cannot drift, "
                                 "set objective.lambda_anchor=0 (the frozen_backbone experiment does)")
            mode = "adapters_disabled" if policy.finetune == "lora" else "frozen_copy"
            self.anchor = AnchorTeacher(policy.backbone, mode, objective.anchor_input)
        self.align = AlignObjective(policy.backbone.token_id, ablation=objective.ablation, tau=objective.tau)
        if objective.lambda_vqa > 0 and cotrain is None:
            raise ValueError("objective.lambda_vqa > 0 needs a VQA corpus: add a `cotrain` node (+experiment=cotrain)")
        if objective.lambda_vqa > 0 and policy.finetune == "frozen":
            raise ValueError("objective.lambda_vqa > 0 with policy.finetune=frozen: VQA co-training would train nothing")
        self.cotrain = cotrain if objective.lambda_vqa > 0 else None
        self.fast_tokenizer = fast_tokenizer
        if objective.lambda_fast > 0:
            rows = policy.action_token_rows
            if fast_tokenizer is None or rows is None:
                raise ValueError("objective.lambda_fast > 0 needs a fitted FAST tokenizer and policy.action_tokens > 0 "
                                 "(+experiment=cotrain_ki sets both)")
            if fast_tokenizer.vocab_size > rows.num_tokens:
                raise ValueError(f"the FAST tokenizer has {fast_tokenizer.vocab_size} tokens but the policy only "
                                 f"{rows.num_tokens} FAST rows: set policy.action_tokens >= fast.vocab_size")

    def label_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """The batch's normalised action targets in the label space (see LABEL_SPACES)."""
        if self.objective.label_space == "normalized":
            return actions
        if self.norm_stats is None:
            raise ValueError("objective.label_space=raw needs the run's NormStats to undo the normalisation; "
                             "pass norm_stats or set objective.label_space=normalized")
        return self.norm_stats.unnormalize_action(actions)

    # ------------------------------------------------------------------ losses
    def compute_losses(self, batch: Batch) -> dict[str, torch.Tensor]:
        fast = None
        if self.objective.lambda_fast > 0:
            ids = self.fast_tokenizer.encode_batch(batch.actions.detach().float().cpu().numpy())
            fast = token_targets(ids, self.policy.action_token_rows.lm_vocab, self.policy.backbone.end_id,
                                 device=batch.actions.device)
        out = self.policy(batch, action_token_inputs=None if fast is None else fast.inputs,
                          grounding=self._episode_grounding(batch))
        L_action = out.action.loss
        terms = {"loss_action": L_action}
        total = L_action
        if fast is not None:
            tl = action_token_loss(out.action_token_logits, fast.targets)
            terms.update(loss_fast=tl.loss, fast_acc=tl.accuracy, fast_tokens_per_chunk=tl.tokens_per_chunk)
            total = total + self.objective.lambda_fast * tl.loss
        if self.cotrain is not None and self.training:  # VQA joins training steps only (validation: robot data)
            vb = self.cotrain.batch_at(self.global_step, self.global_rank).to(batch.images.device)
            L_vqa = self.policy.backbone.answer_loss(vb.images, vb.questions, vb.answers)
            terms["loss_vqa"] = L_vqa
            total = total + self.objective.lambda_vqa * L_vqa
        if self.anchor is not None:
            t = self.anchor.hidden_states(out.backbone, batch.images, batch.instructions)
            m = out.backbone.vision_mask | out.backbone.text_mask
            res = anchor_loss(out.backbone.hidden_states, t, m, self.anchor_layers, self.objective.anchor_reduction)
            terms["loss_anchor"] = res.loss
            total = total + self.objective.lambda_anchor * res.loss
        else:
            terms["loss_anchor"] = torch.zeros((), device=L_action.device)
        logits = out.align_logits if self.objective.lambda_align > 0 else out.align_logits.detach()
        al = self.align(logits, self.label_actions(batch.actions), batch.action_is_pad)
        terms["loss_align"] = al.loss
        if self.objective.lambda_align > 0:
            total = total + self.objective.lambda_align * al.loss
        terms["loss"] = total
        terms["align_acc"] = al.accuracy
        terms["align_labelled"] = al.labelled_fraction
        for k, v in out.action.metrics.items():
            terms[f"action_{k}"] = v
        return terms

    def _log_terms(self, terms: dict[str, torch.Tensor], split: str, batch_size: int) -> None:
        on_step = split == "train"
        for k, v in terms.items():
            self.log(f"{split}/{k}", v.detach().float(), on_step=on_step, on_epoch=not on_step,
                     prog_bar=k in ("loss", "loss_action", "align_acc"), batch_size=batch_size, sync_dist=not on_step)

    def setup(self, stage: str) -> None:
        # Before the callbacks' on_fit_start (the head warm-up): a head that reads the answer relative to the
        # gripper un-normalises the proprio with the bounds this run normalises it with.
        if self.policy.reads_answer_relative:
            stats = run_norm_stats(self)
            if stats is None:
                raise ValueError("policy.locator.relative needs the run's proprio normalisation: fit with a datamodule "
                                 "that computes norm_stats, or pass norm_stats to the module")
            self.policy.set_proprio_bounds(stats.proprio_q01, stats.proprio_q99)

    def on_fit_start(self) -> None:
        # The head warm-up (a callback: its hook runs first) or the resumed checkpoint usually set it.
        if self.policy.reads_locator_once and self.episode_grounding is None:
            from anchoralign.training.head_warmup import first_frame_grounding

            dm = self.trainer.datamodule
            sets = [getattr(dm, "train_set", None), getattr(dm, "val_set", None)]
            if dm is None or sets[0] is None:
                raise ValueError("policy.locator.read_at=first reads each episode's first frame from the run's "
                                 "DataModule; fit with a datamodule, or set policy.locator.read_at=every")
            crop = getattr(getattr(dm, "augment", None), "crop_area", None)
            self.set_episode_grounding(first_frame_grounding(self.policy, [d for d in sets if d is not None], crop,
                                                             source=getattr(dm, "source", None)))
        # A pretrained backbone is loaded in eval mode; training runs in train mode (the frozen arm
        # keeps its backbone in eval through VLAPolicy.train, the anchor copy through AnchorTeacher.train).
        self.train()

    # ------------------------------------------------------------------ the locator's episode answers
    def set_episode_grounding(self, table: torch.Tensor) -> None:
        self.episode_grounding = table.detach().float().cpu()

    def _episode_grounding(self, batch: Batch) -> torch.Tensor | None:
        if not self.policy.reads_locator_once:
            return None
        from anchoralign.models.grounding import per_episode

        if self.episode_grounding is None:
            raise RuntimeError("policy.locator.read_at=first but no first-frame answers were computed: "
                               "they are made at fit start (LightningModule.on_fit_start)")
        return per_episode(self.episode_grounding, batch.episode_index, batch.frame_index).to(batch.proprio.device)

    def training_step(self, batch: Batch, batch_idx: int):
        terms = self.compute_losses(batch)
        self._log_terms(terms, "train", len(batch))
        return terms["loss"]

    def validation_step(self, batch: Batch, batch_idx: int):
        terms = self.compute_losses(batch)
        self._log_terms(terms, "val", len(batch))

    # ------------------------------------------------------------------ optim
    def configure_optimizers(self):
        o = self.optim_cfg
        params = self.policy.trainable_parameters()
        if not params:
            raise ValueError("nothing to train: every policy parameter is frozen")
        bb = {id(p) for p in self.policy.backbone.parameters()}
        groups = [{"params": [p for p in params if id(p) in bb], "lr": o.lr},
                  {"params": [p for p in params if id(p) not in bb], "lr": o.lr * o.head_lr_scale}]
        opt = torch.optim.AdamW([g for g in groups if g["params"]], lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
        sched = lr_schedule(opt, o, trainer_max_steps(self))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    # ------------------------------------------------------------------ checkpoint payload
    def on_save_checkpoint(self, checkpoint: dict) -> None:
        stats = run_norm_stats(self)
        checkpoint[CKPT_KEY] = {
            "config": self.run_config,
            "norm_stats": None if stats is None else stats.to_dict(),
            "chunk_size": self.policy.chunk_size,
            "action_dim": int(self.policy.action_head.action_dim),
            "meta": self.meta,
            "fast_tokenizer": None if self.fast_tokenizer is None else self.fast_tokenizer.to_dict(),
            "episode_grounding": self.episode_grounding,
        }

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        payload = checkpoint.get(CKPT_KEY) or {}
        if payload.get("norm_stats") and self.norm_stats is None:
            self.norm_stats = NormStats.from_dict(payload["norm_stats"])
        if payload.get("fast_tokenizer"):  # the tokenizer the run's FAST rows were trained with
            self.fast_tokenizer = FastTokenizer.from_dict(payload["fast_tokenizer"])
        if payload.get("episode_grounding") is not None:  # a resumed run skips the warm-up that made it
            self.set_episode_grounding(payload["episode_grounding"])
