"""The episode-level protocol every dataset reader implements (LeRobot, RLDS, ...).

A reader exposes a dataset as episodes of time steps, already in the project
conventions (docs/design.md §4), so that everything downstream (chunking, normalisation,
augmentation, the DataModule) is source-agnostic:

- ``actions(ep)`` is ``float32 [T, 7]``: ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``
  in the robot base frame, gripper in ``[0, 1]`` with 1 = closed.
- ``states(ep)`` is ``float32 [T, 8]``: end-effector position (3), axis-angle (3),
  gripper finger qpos (2).
- ``frame_images(ep, t)`` maps camera names (``front`` then ``wrist``) to ``uint8 [H, W, 3]``.

**Mapping conventions is the reader's job.** Each source maps its own dataset's
conventions into ours before returning arrays: e.g. a dataset whose gripper is
``-1 = closed, +1 = open`` must return ``(1 - g) / 2`` (LIBERO's RLDS actions are the raw
robosuite values, ``+1 = closed, -1 = open``, so they map as ``(g + 1) / 2``); a dataset with a
different action layout needs an explicit mapping chosen in its config. Nothing after
the reader knows which dataset the arrays came from.

Readers must be picklable and cheap to copy before any decoding happens: DataLoader
workers fork after the source is built, so heavy handles (video decoders, file
handles) are opened lazily, per process, on first use.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np


class DatasetFormatError(ValueError):
    """A dataset on disk is malformed or does not match the config.

    The message always names the file and the field (or feature) that is wrong and
    says what to do about it.
    """

    def __init__(self, path: str | Path, field: str, problem: str, fix: str = ""):
        self.path = str(path)
        self.field = field
        msg = f"{self.path}: field '{field}': {problem}"
        if fix:
            msg += f" -> {fix}"
        super().__init__(msg)


@runtime_checkable
class EpisodeSource(Protocol):
    """A dataset seen as episodes; see the module docstring for the conventions."""

    @property
    def source_path(self) -> Path:
        """Root of the dataset on disk (used in error messages)."""
        ...

    @property
    def num_episodes(self) -> int: ...

    @property
    def fps(self) -> float: ...

    @property
    def camera_names(self) -> tuple[str, ...]:
        """Project camera names in order, a prefix of ``("front", "wrist")``."""
        ...

    def episode_length(self, ep: int) -> int: ...

    def instruction(self, ep: int) -> str: ...

    def actions(self, ep: int) -> np.ndarray:
        """``float32 [T, 7]`` in the project convention (gripper 1 = closed)."""
        ...

    def states(self, ep: int) -> np.ndarray:
        """``float32 [T, 8]`` proprio in the project convention."""
        ...

    def frame_images(self, ep: int, t: int) -> dict[str, np.ndarray]:
        """Camera name -> ``uint8 [H, W, 3]`` for step ``t`` of episode ``ep``."""
        ...


def episode_lengths(source: EpisodeSource) -> np.ndarray:
    """All episode lengths as an int64 array."""
    return np.asarray([source.episode_length(e) for e in range(source.num_episodes)], dtype=np.int64)


def validate_episode_arrays(source: EpisodeSource, ep: int, actions: np.ndarray, states: np.ndarray) -> None:
    """Shape and finiteness checks shared by every reader; raises DatasetFormatError."""
    T = source.episode_length(ep)
    where = source.source_path
    if actions.shape != (T, 7):
        raise DatasetFormatError(where, "action", f"episode {ep} has action shape {actions.shape}, expected ({T}, 7)")
    if states.shape != (T, 8):
        raise DatasetFormatError(where, "state", f"episode {ep} has state shape {states.shape}, expected ({T}, 8)")
    for name, arr in (("action", actions), ("state", states)):
        bad = ~np.isfinite(arr)
        if bad.any():
            t, d = np.argwhere(bad)[0]
            raise DatasetFormatError(
                where, name, f"episode {ep} has a non-finite value (NaN/inf) at step {t}, dim {d}",
                "clean or drop that episode before training")


# Gripper conventions seen in the wild, named "<value when closed>_<value when open>".
# Ours is "1_0" (docs/design.md §4). LIBERO's raw actions, as stored in OpenVLA's RLDS LIBERO
# set too, are "1_-1" (+1 closes); OpenVLA's `1 - clip(a, 0, 1)` happens only when loading.
# "0_1" (0 = closed, 1 = open) is what OpenVLA's loader hands its model.
GRIPPER_CONVENTIONS = ("1_0", "1_-1", "-1_1", "0_1")


def map_gripper(g: np.ndarray, convention: str) -> np.ndarray:
    """Map a dataset's gripper values into ours (1 = closed, 0 = open), clipped to [0, 1]."""
    if convention == "1_0":
        out = g
    elif convention == "1_-1":
        out = (g + 1.0) / 2.0
    elif convention == "-1_1":
        out = (1.0 - g) / 2.0
    elif convention == "0_1":
        out = 1.0 - g
    else:
        raise ValueError(
            f"unknown gripper convention '{convention}': use one of {GRIPPER_CONVENTIONS} "
            "(value when closed, underscore, value when open)")
    return np.clip(out, 0.0, 1.0).astype(np.float32, copy=False)
