"""Inputs shared by the policy tests: normalisation statistics and a raw observation."""

import numpy as np

from anchoralign.data.normalize import NormStats


def stats():
    return NormStats(action_q01=[-0.5] * 6 + [0], action_q99=[0.5] * 6 + [1], proprio_q01=[-1] * 8, proprio_q99=[1] * 8)


class Obs:
    def __init__(self, seed=0, size=64):
        rng = np.random.default_rng(seed)
        self.images = {c: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for c in ("front", "wrist")}
        self.proprio = rng.normal(0, 0.3, 8).astype(np.float32)
        self.instruction = "pick up the red mug and place it on the plate"
