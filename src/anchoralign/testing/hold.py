"""A callback that holds training at a step until a file appears, so a test can act on a run at a
known point (requeue it, kill it) without racing the run's speed.

Tests used to wait for a periodic checkpoint and then act; on a fast machine the run finished
before the action landed. Holding makes the point exact and costs nothing when the file exists
(a resumed run passes straight through).
"""

from __future__ import annotations

import time
from pathlib import Path

import lightning.pytorch as pl


class HoldAtStep(pl.Callback):
    """Before optimizer step `step + 1` runs, wait until `until` exists (or the run gets SIGTERM).

    `step` counts finished optimizer steps (trainer.global_step), so `step=4` holds right after the
    fourth step's periodic checkpoint is written. On SIGTERM the hold lets go and Lightning's own
    SIGTERM handling ends the run, as it would mid-batch.
    """

    def __init__(self, step: int, until: str, timeout_s: float = 600.0, poll_s: float = 0.05) -> None:
        if step < 0:
            raise ValueError(f"HoldAtStep: step must be >= 0, got {step}")
        self.step, self.until, self.timeout_s, self.poll_s = int(step), Path(until), float(timeout_s), float(poll_s)

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch, batch_idx: int) -> None:
        if trainer.global_step != self.step:
            return
        end = time.monotonic() + self.timeout_s
        while not self.until.exists() and not getattr(trainer, "received_sigterm", False):
            if time.monotonic() > end:
                raise TimeoutError(f"HoldAtStep: {self.until} did not appear within {self.timeout_s:.0f} s "
                                   f"(held before step {self.step + 1})")
            time.sleep(self.poll_s)
