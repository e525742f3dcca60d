"""What the rollout runner needs from a policy (expert, random, or a trained VLA)."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class RolloutPolicy(Protocol):
    """A policy acting in an env. Actions are in the project convention (docs/design.md §4),
    de-normalised: 7-D [dx, dy, dz, droll, dpitch, dyaw, gripper], gripper in [0, 1], 1 = closed.
    """

    chunk_size: int  # actions returned per query (1 for a per-step policy)

    def reset(self) -> None: ...

    def act_chunk(self, obs) -> np.ndarray:  # obs: anchoralign.sim.tabletop.Observation -> [chunk_size, 7]
        ...
