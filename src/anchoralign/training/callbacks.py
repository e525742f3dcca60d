"""Training callbacks: throughput and learning rate as `train/` scalars."""

from __future__ import annotations

import time
from collections import deque

import lightning as pl


class ThroughputMonitor(pl.Callback):
    """Logs `train/samples_per_s` over the last `window` steps, wall clock between step ends
    (so data loading counts), and `train/lr`."""

    # Not Lightning's `lightning.pytorch.callbacks.ThroughputMonitor(batch_size_fn=len)` (same name, another
    # contract): it measures the same windowed rate, but writes it as `train/samples_per_sec` (plus
    # batches_per_sec and device/ copies) straight to the loggers on log_every_n_steps steps, never
    # through `LightningModule.log`; so the rate would reach neither the progress bar nor
    # `trainer.callback_metrics`, which become metrics.json's `final`; and it logs no lr
    # (LearningRateMonitor's `lr-AdamW` would not reach `final` either). Keeping these ~20 lines keeps
    # `train/samples_per_s` and `train/lr` on the progress bar, in TensorBoard and in metrics.json, under
    # the names tests/test_train.py checks.

    def __init__(self, window: int = 10):
        self.window = max(1, int(window))
        self._ends: deque[tuple[float, int]] = deque(maxlen=self.window + 1)

    def on_train_start(self, trainer, pl_module):
        self._ends.clear()
        self._ends.append((time.perf_counter(), 0))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self._ends.append((time.perf_counter(), len(batch)))
        (t0, _), (t1, _) = self._ends[0], self._ends[-1]
        n = sum(k for _, k in list(self._ends)[1:])
        if t1 > t0:
            pl_module.log("train/samples_per_s", n / (t1 - t0), on_step=True, on_epoch=False, prog_bar=True,
                          batch_size=len(batch))
        if trainer.optimizers:
            pl_module.log("train/lr", trainer.optimizers[0].param_groups[0]["lr"], on_step=True, on_epoch=False,
                          batch_size=len(batch))
