"""Draws from a seed of their own, leaving the run's generator where it was."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch


@contextmanager
def own_seed(seed: int) -> Iterator[None]:
    """Inside, CPU draws (module initialisation) come from `seed`; after, the global CPU generator
    goes on exactly as it was, so whatever draws later (batch order, augmentation, dropout) follows the
    run's seed whether or not this block ran. Only the CPU generator is forked and seeded: weights are
    drawn on the CPU, and touching the CUDA generators would initialise CUDA where it is never used."""
    with torch.random.fork_rng(devices=[]):
        torch.default_generator.manual_seed(int(seed))
        yield
