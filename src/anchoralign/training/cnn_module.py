"""The LightningModule of the no-VLM baseline (`+experiment=cnn_baseline`, models/cnn_policy.py).

Behaviour cloning only: L = L_action, the masked L1 of the VLA's head, logged as `train/loss_action`
(and `train/loss`, so the progress bar, the checkpoints and the sweep's aggregation read the same
keys as for the VLA arms) and under `val/`. The optimiser is the shared `optim` group (AdamW and
transformers' warmup/cosine schedule, training/module.lr_schedule). The checkpoint carries the run
config, the normalisation stats and the CNN's config under the same payload key as the VLA's, so
`models.artefact.load_policy` loads a `.ckpt` of either.
"""

from __future__ import annotations

import lightning as pl
import torch

from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import Batch
from anchoralign.models.artefact import CKPT_KEY
from anchoralign.models.cnn_policy import FiLMCNNPolicy
from anchoralign.training.module import OptimConfig, lr_schedule, run_norm_stats, trainer_max_steps


class CNNPolicyModule(pl.LightningModule):
    def __init__(self, policy: FiLMCNNPolicy, optim: OptimConfig, norm_stats: NormStats | None = None,
                 config: dict | None = None, meta: dict | None = None):
        super().__init__()
        self.policy = policy
        self.optim_cfg = optim
        self.norm_stats = norm_stats
        self.run_config = config or {}
        self.meta = dict(meta or {})

    def _step(self, batch: Batch, split: str) -> torch.Tensor:
        loss = self.policy.loss(batch)
        on_step = split == "train"
        for k in ("loss", "loss_action"):
            self.log(f"{split}/{k}", loss.detach(), on_step=on_step, on_epoch=not on_step, prog_bar=k == "loss",
                     batch_size=len(batch), sync_dist=not on_step)
        return loss

    def training_step(self, batch: Batch, batch_idx: int):
        return self._step(batch, "train")

    def validation_step(self, batch: Batch, batch_idx: int):
        self._step(batch, "val")

    def configure_optimizers(self):
        o = self.optim_cfg
        opt = torch.optim.AdamW(self.policy.trainable_parameters(), lr=o.lr, betas=o.betas, weight_decay=o.weight_decay)
        return {"optimizer": opt,
                "lr_scheduler": {"scheduler": lr_schedule(opt, o, trainer_max_steps(self)), "interval": "step"}}

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        stats = run_norm_stats(self)
        checkpoint[CKPT_KEY] = {"config": self.run_config, "norm_stats": None if stats is None else stats.to_dict(),
                                "chunk_size": self.policy.chunk_size, "action_dim": self.policy.action_dim,
                                "meta": self.meta, "cnn_policy": self.policy.config.to_dict()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        payload = checkpoint.get(CKPT_KEY) or {}
        if payload.get("norm_stats") and self.norm_stats is None:
            self.norm_stats = NormStats.from_dict(payload["norm_stats"])
