"""CALVIN's long-horizon protocol (docs/design.md §7.4), independent of the `calvin` packages.

1000 chains of 5 subtasks from `get_sequences`, 360 steps per subtask, the env is not reset between
subtasks but the policy is, success of a subtask = the task oracle finds it between the state at the
subtask's start and now, a chain stops at its first failure. Metrics: SR@k = #(completed ≥ k) / N,
average length = mean(completed) ∈ [0, 5].
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

NUM_SEQUENCES = 1000
EP_LEN = 360
CHAIN_LEN = 5


def chain_metrics(completed: Sequence[int], chain_len: int = CHAIN_LEN) -> dict[str, float]:
    c = np.asarray(list(completed), dtype=int)
    if c.size == 0:
        return {**{f"sr@{k}": 0.0 for k in range(1, chain_len + 1)}, "avg_len": 0.0, "chains": 0}
    if c.min() < 0 or c.max() > chain_len:
        raise ValueError(f"completed subtasks must be in 0..{chain_len}")
    out = {f"sr@{k}": float(np.mean(c >= k)) for k in range(1, chain_len + 1)}
    out["avg_len"] = float(c.mean())
    out["chains"] = int(c.size)
    return out


def to_calvin_action(a: np.ndarray) -> np.ndarray:
    """Project convention -> CALVIN relative action: same 6 deltas, gripper 1 = open / −1 = close."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.shape != (7,) or not np.all(np.isfinite(a)):
        raise ValueError(f"action must be 7 finite numbers, got {a!r}")
    out = np.clip(a, -1.0, 1.0)
    out[6] = 1.0 - 2.0 * float(np.clip(a[6], 0.0, 1.0))
    return out


def euler_to_axisangle(e: np.ndarray) -> np.ndarray:
    """xyz Euler (CALVIN's tcp orientation) -> axis-angle, the project's proprio convention."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", np.asarray(e, dtype=np.float64)).as_rotvec()
