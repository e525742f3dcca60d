"""The LIBERO evaluation protocol as data and small functions (docs/design.md §7.1-7.3), kept free of the
`libero` package so it is unit-tested here; `env.py` binds it to the real simulator.

- 50 fixed init states per task, `env.reset(); obs = env.set_init_state(init_states[k])`;
- 10 settle steps of the no-op `[0,0,0,0,0,0,-1]` first, not counted in the horizon;
- policy-step horizons 220 / 280 / 300 / 520 / 400 (spatial / object / goal / 10 / 90);
- 256×256 renders rotated 180° (`img[::-1, ::-1]`) before resizing for the policy;
- state = [eef_pos, axis-angle(eef_quat), gripper_qpos]; gripper −1 opens, +1 closes.
LIBERO-PRO: each axis is a regenerated suite `<suite>_<suffix>`; the score is the mean of the cells.
LIBERO-Plus: variants tagged by category and difficulty 1..5 in `task_classification.json`, one
episode each from `initial_states[0]`; "Total" is the pooled success.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
NUM_WAIT_STEPS = 10
EPISODES_PER_TASK = 50
NOOP_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
RENDER_SIZE = 256

# LIBERO-PRO axes -> the suffix of the suite perturbation.py writes (bddl_files/<suite>_<suffix>/).
PRO_SUFFIX = {"clean": None, "object_swap": "object", "position_swap": "swap", "language_rephrase": "lan",
              "task": "task", "environment": "env"}
# LIBERO-Plus categories (task_classification.json "category") by our axis names.
PLUS_CATEGORY = {"camera": "camera", "robot_init": "robot", "language_rewrite": "language", "lighting": "light",
                 "background": "background", "sensor_noise": "noise", "layout": "layout"}


def base_suite(suite: str) -> str:
    for s in sorted(SUITES, key=len, reverse=True):
        if suite == s or suite.startswith(s + "_"):
            return s
    raise ValueError(f"unknown LIBERO suite {suite!r}; choose one of {', '.join(SUITES)}")


def max_steps(suite: str) -> int:
    return MAX_STEPS[base_suite(suite)]


def pro_suite(suite: str, axis: str) -> str:
    if axis not in PRO_SUFFIX:
        raise ValueError(f"LIBERO-PRO has no axis {axis!r}; choose one of {', '.join(PRO_SUFFIX)}")
    suffix = PRO_SUFFIX[axis]
    return suite if suffix is None else f"{suite}_{suffix}"


def episode_slot(episode: int, n_tasks: int, n_inits: int = EPISODES_PER_TASK) -> tuple[int, int]:
    """Episode k of a cell -> (task, init state): tasks first, so a few episodes cover every task."""
    if n_tasks < 1:
        raise ValueError("a suite needs at least one task")
    task, init = episode % n_tasks, episode // n_tasks
    if init >= n_inits:
        raise ValueError(f"episode {episode} needs init state {init}, but tasks have {n_inits}")
    return task, init


def flip(img: np.ndarray) -> np.ndarray:
    """LIBERO renders upside-down relative to its training data: rotate 180°."""
    return np.ascontiguousarray(np.asarray(img)[::-1, ::-1])


def resize(img: np.ndarray, size: int) -> np.ndarray:
    if img.shape[0] == size and img.shape[1] == size:
        return img
    import cv2

    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def to_libero_action(a: np.ndarray) -> np.ndarray:
    """Project convention (gripper 1 = closed, in [0, 1]) -> LIBERO's (+1 closes, −1 opens)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.shape != (7,) or not np.all(np.isfinite(a)):
        raise ValueError(f"action must be 7 finite numbers, got {a!r}")
    out = np.clip(a, -1.0, 1.0)
    out[6] = 2.0 * float(np.clip(a[6], 0.0, 1.0)) - 1.0
    return out


def quat2axisangle(q_xyzw: np.ndarray) -> np.ndarray:
    q = np.asarray(q_xyzw, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = math.sqrt(max(1.0 - w * w, 0.0))
    if den < 1e-8:
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(w) / den


def proprio(obs: Mapping[str, Any]) -> np.ndarray:
    return np.concatenate([
        np.asarray(obs["robot0_eef_pos"], dtype=np.float64),
        quat2axisangle(obs["robot0_eef_quat"]),
        np.asarray(obs["robot0_gripper_qpos"], dtype=np.float64),
    ]).astype(np.float32)


def plus_variants(classification: Iterable[Mapping[str, Any]], suite: str, axis: str, level: int) -> list[str]:
    """Task names of one LIBERO-Plus cell: the suite's variants of a category at a difficulty level."""
    if axis not in PLUS_CATEGORY:
        raise ValueError(f"LIBERO-Plus has no axis {axis!r}; choose one of {', '.join(PLUS_CATEGORY)}")
    want = PLUS_CATEGORY[axis]
    out = []
    for t in classification:
        cat = str(t.get("category", "")).lower()
        if not cat.startswith(want):
            continue
        if t.get("difficulty_level") is None or int(t["difficulty_level"]) != int(level):
            continue
        if str(t.get("suite", suite)) not in (suite, base_suite(suite)):
            continue
        out.append(str(t["name"]))
    return out


def pro_total(cells: Sequence[Any]) -> float:
    """LIBERO-PRO "Total": the unweighted mean of the suite×axis cells."""
    rates = [c.success_rate for c in cells if c.episodes]
    return sum(rates) / len(rates) if rates else 0.0
