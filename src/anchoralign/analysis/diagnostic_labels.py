"""Ground-truth label rules, action-head discretisation, questions and answer parsing of the
language-action diagnostic (paper appendix "Language-Action Diagnostic: Dataset Construction").

Four axes, each a pure numpy function of one episode's action array ``[T, 7]`` (project
convention: ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``, gripper in [0, 1], 1 = closed):

- direction: dominant axis of the per-frame translation (ties x > y > z), magnitude filter
  ‖d_t‖ ≥ μ (μ = 0.001), consistency filter ℓ_t = ℓ_{t+j} for j = 1..K (K = 5);
- task completion: openness o_t = [g_t < θ] (θ = 0.5); t_end = the last t with o_{t−1} ≠ o_t;
  c_t = [t ≥ t_end]; episodes with no transition are excluded;
- grasp: pick t_p (first open→closed), place t_r (first closed→open after t_p); episodes
  lacking either are excluded; three stages [0, t_p−1], [t_p, t_r−1], [t_r, T−1], 10 frames
  sampled per stage with a seeded generator; the label is the instantaneous open/closed state;
- orientation: windows of W = 7 frames (stride 1), cumulative (Φ, Θ, Ψ) and M = ‖·‖;
  M < 0.57° discarded (noise gate), M < 1° is ``no_rotation``, otherwise the dominant axis and
  its sign give one of six classes (ties roll > pitch > yaw).

Units. The paper's thresholds are physical (μ on the displacement, the orientation gates in
degrees). ``LabelRules.translation_unit`` (metres per action unit) and ``rotation_unit``
(radians per action unit) convert our actions; their defaults are robosuite OSC_POSE's
output range (0.05 m and 0.5 rad per unit at |a| = 1), the convention of our data.

Our choices where the paper is silent (documented so results can be read):
- a frame whose translation is exactly zero has no top-1 label, so it never counts as
  consistent; the last K frames of an episode cannot be checked and are dropped;
- orientation signs: +roll (right-hand about +x, forward) is ``roll_ccw``, +pitch (about +y,
  left) tips the gripper's forward axis down, so it is ``pitch_down``; +yaw (about +z, up)
  turns towards +y, so it is ``yaw_left``;
- the action head is read with *the same rules* applied to its predicted chunks: direction
  from the mean translation of the chunk's first K+1 steps (the window the consistency filter
  checks; the cones of the dominant-axis rule are convex, so the ground-truth chunk of a kept
  frame always gets the frame's label), grasp from the chunk's first gripper command,
  orientation from the sum of the chunk's first W rotations (or, for chunks shorter than W, of
  the first actions of the next W chunks), task completion from the last transition of the
  episode's timeline of first gripper commands (non-causal: it reads the whole episode).
- the questions for direction, grasp and orientation are our templates; the task-completion
  question is the appendix's, verbatim.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from anchoralign.sim.tabletop.vocabulary import DIRECTION_WORDS
from anchoralign.sim.tabletop.vqa import T_TASK_DIRECTION, T_TASK_DONE

AXES: tuple[str, ...] = ("direction", "task_completion", "grasp", "orientation")
COMPLETION_CLASSES: tuple[str, ...] = ("no", "yes")
GRASP_CLASSES: tuple[str, ...] = ("open", "closed")
ORIENTATION_CLASSES: tuple[str, ...] = (
    "no_rotation", "roll_cw", "roll_ccw", "pitch_up", "pitch_down", "yaw_left", "yaw_right")
# (axis, sign>0) -> class id; see the module docstring for the sign conventions.
_ORIENT_POS = {0: 2, 1: 4, 2: 5}  # +roll: ccw, +pitch: down, +yaw: left
_ORIENT_NEG = {0: 1, 1: 3, 2: 6}
CLASSES: dict[str, tuple[str, ...]] = {
    "direction": DIRECTION_WORDS, "task_completion": COMPLETION_CLASSES,
    "grasp": GRASP_CLASSES, "orientation": ORIENTATION_CLASSES}
NO_LABEL = -1  # an unparseable answer, or a frame without a top-1 label

QUESTIONS: dict[str, str] = {
    # the paper's two templates; the embedded world's VQA corpus asks them too (sim.tabletop.vqa)
    "direction": T_TASK_DIRECTION[0],
    "task_completion": T_TASK_DONE[0],
    "grasp": "Is the robot's gripper open or closed? Answer in one word: open or closed.",
    "orientation": "The robot's task is: {task}. How will the robot's gripper rotate next? Answer with one of: no rotation, "
                   "roll clockwise, roll counterclockwise, pitch up, pitch down, yaw left or yaw right.",
}


@dataclass(frozen=True)
class LabelRules:
    """The appendix's thresholds (defaults) and the unit conversion of our actions."""

    direction_mu: float = 0.001  # metres (after translation_unit)
    consistency_k: int = 5
    gripper_theta: float = 0.5
    grasp_frames_per_stage: int = 10
    orientation_window: int = 7
    orientation_noise_deg: float = 0.57
    orientation_norot_deg: float = 1.0
    translation_unit: float = 0.05  # metres per action unit (OSC_POSE output_max)
    rotation_unit: float = 0.5  # radians per action unit (OSC_POSE output_max)
    seed: int = 0

    def __post_init__(self):
        problems = []
        if self.direction_mu < 0:
            problems.append(f"direction_mu={self.direction_mu} must be >= 0")
        if self.consistency_k < 0:
            problems.append(f"consistency_k={self.consistency_k} must be >= 0")
        if not 0 < self.gripper_theta < 1:
            problems.append(f"gripper_theta={self.gripper_theta} must be in (0, 1)")
        if self.grasp_frames_per_stage < 1:
            problems.append(f"grasp_frames_per_stage={self.grasp_frames_per_stage} must be >= 1")
        if self.orientation_window < 1:
            problems.append(f"orientation_window={self.orientation_window} must be >= 1")
        if not 0 <= self.orientation_noise_deg <= self.orientation_norot_deg:
            problems.append("need 0 <= orientation_noise_deg <= orientation_norot_deg "
                            f"(got {self.orientation_noise_deg}, {self.orientation_norot_deg})")
        if self.translation_unit <= 0 or self.rotation_unit <= 0:
            problems.append("translation_unit and rotation_unit must be > 0")
        if problems:
            raise ValueError("invalid diagnostic label rules: " + "; ".join(problems))


@dataclass
class AxisLabels:
    """Labels of one axis for one episode: class ids at the kept frame indices."""

    axis: str
    frames: np.ndarray  # int64 [n] kept frame indices (ascending)
    labels: np.ndarray  # int64 [n] class ids into CLASSES[axis]
    excluded: str = ""  # why the whole episode was excluded ("" if it was not)

    def __len__(self) -> int:
        return len(self.frames)


def _check_actions(actions: np.ndarray) -> np.ndarray:
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 7:
        raise ValueError(f"an episode's actions must be [T, 7] (got shape {a.shape})")
    return a


def _empty(axis: str, why: str = "") -> AxisLabels:
    return AxisLabels(axis, np.zeros(0, np.int64), np.zeros(0, np.int64), why)


# ----------------------------------------------------------------------------- direction

def dominant_direction(d: np.ndarray) -> np.ndarray:
    """Top-1 direction id per row of ``[..., 3]`` translations; NO_LABEL for a zero vector.

    np.argmax returns the first maximum, which is the x > y > z tie priority.
    """
    d = np.asarray(d, dtype=np.float64)
    axis = np.abs(d).argmax(axis=-1)
    val = np.take_along_axis(d, axis[..., None], axis=-1)[..., 0]
    out = axis * 2 + (val < 0)
    return np.where(val == 0, NO_LABEL, out).astype(np.int64)


def direction_labels(actions: np.ndarray, rules: LabelRules = LabelRules()) -> AxisLabels:
    a = _check_actions(actions)
    d = a[:, :3]
    top1 = dominant_direction(d)
    T, K = len(a), rules.consistency_k
    keep = np.linalg.norm(d * rules.translation_unit, axis=1) >= rules.direction_mu
    keep &= top1 != NO_LABEL
    consistent = np.zeros(T, bool)
    if T > K:
        consistent[: T - K] = True
        for j in range(1, K + 1):
            consistent[: T - K] &= top1[: T - K] == top1[j: T - K + j]
    keep &= consistent
    frames = np.flatnonzero(keep)
    return AxisLabels("direction", frames, top1[frames])


# ----------------------------------------------------------------------------- gripper axes

def openness(gripper: np.ndarray, theta: float) -> np.ndarray:
    """o_t = 1 if g_t < θ (open) else 0 (closed)."""
    return (np.asarray(gripper, dtype=np.float64) < theta).astype(np.int64)


def last_transition(gripper: np.ndarray, theta: float) -> int | None:
    """t_end = max{t : o_{t−1} ≠ o_t}, or None when the gripper never changes state."""
    o = openness(gripper, theta)
    changes = np.flatnonzero(o[1:] != o[:-1]) + 1
    return int(changes[-1]) if len(changes) else None


def completion_labels(actions: np.ndarray, rules: LabelRules = LabelRules()) -> AxisLabels:
    a = _check_actions(actions)
    t_end = last_transition(a[:, 6], rules.gripper_theta)
    if t_end is None:
        return _empty("task_completion", "no gripper transition")
    frames = np.arange(len(a), dtype=np.int64)
    return AxisLabels("task_completion", frames, (frames >= t_end).astype(np.int64))


def pick_place_events(gripper: np.ndarray, theta: float) -> tuple[int, int] | None:
    """(t_p, t_r): first open→closed transition, then the first closed→open one after it."""
    o = openness(gripper, theta)
    picks = np.flatnonzero((o[:-1] == 1) & (o[1:] == 0)) + 1
    if not len(picks):
        return None
    t_p = int(picks[0])
    places = np.flatnonzero((o[t_p:-1] == 0) & (o[t_p + 1:] == 1)) + t_p + 1
    if not len(places):
        return None
    return t_p, int(places[0])


def grasp_labels(actions: np.ndarray, rules: LabelRules = LabelRules(), episode_index: int = 0) -> AxisLabels:
    """Seeded per (rules.seed, episode_index), so a frame set does not depend on episode order."""
    a = _check_actions(actions)
    ev = pick_place_events(a[:, 6], rules.gripper_theta)
    if ev is None:
        return _empty("grasp", "no complete pick-and-place gripper pattern")
    t_p, t_r = ev
    rng = np.random.default_rng([int(rules.seed), int(episode_index)])
    picked = []
    for lo, hi in ((0, t_p), (t_p, t_r), (t_r, len(a))):
        stage = np.arange(lo, hi)
        n = min(rules.grasp_frames_per_stage, len(stage))
        picked.append(rng.choice(stage, size=n, replace=False))
    frames = np.sort(np.concatenate(picked)).astype(np.int64)
    return AxisLabels("grasp", frames, 1 - openness(a[frames, 6], rules.gripper_theta))


# ----------------------------------------------------------------------------- orientation

def _window_rotation(windows: np.ndarray, rules: LabelRules) -> np.ndarray:
    """(Φ, Θ, Ψ) in radians of rotation windows ``[n, W, 3]`` (action units).

    One summation order for the ground truth and the action head, so an exact copy of the
    data's chunk gets bit-identical sums (labels near a gate cannot flip by rounding).
    """
    total = np.zeros((windows.shape[0], 3))
    for k in range(windows.shape[1]):
        total = total + windows[:, k] * rules.rotation_unit
    return total


def orientation_class(cum_rot_rad: np.ndarray, rules: LabelRules = LabelRules()) -> tuple[np.ndarray, np.ndarray]:
    """(class ids, passed-noise-gate mask) for cumulative rotations ``[n, 3]`` in radians."""
    r = np.asarray(cum_rot_rad, dtype=np.float64).reshape(-1, 3)
    mag = np.degrees(np.linalg.norm(r, axis=1))
    axis = np.abs(r).argmax(axis=1)
    positive = np.take_along_axis(r, axis[:, None], axis=1)[:, 0] > 0
    cls = np.where(positive, np.vectorize(_ORIENT_POS.get)(axis), np.vectorize(_ORIENT_NEG.get)(axis))
    cls = np.where(mag < rules.orientation_norot_deg, 0, cls).astype(np.int64)
    return cls, mag >= rules.orientation_noise_deg


def orientation_labels(actions: np.ndarray, rules: LabelRules = LabelRules()) -> AxisLabels:
    """One sample per window start t (stride 1); ``frames`` holds the window's first frame."""
    a = _check_actions(actions)
    W = rules.orientation_window
    if len(a) < W:
        return _empty("orientation", f"episode shorter than the window W={W}")
    windows = np.stack([a[t: t + W, 3:6] for t in range(len(a) - W + 1)])  # [T-W+1, W, 3]
    cls, gate = orientation_class(_window_rotation(windows, rules), rules)
    frames = np.flatnonzero(gate).astype(np.int64)
    return AxisLabels("orientation", frames, cls[frames])


def episode_labels(actions: np.ndarray, rules: LabelRules = LabelRules(), episode_index: int = 0) -> dict[str, AxisLabels]:
    return {
        "direction": direction_labels(actions, rules),
        "task_completion": completion_labels(actions, rules),
        "grasp": grasp_labels(actions, rules, episode_index),
        "orientation": orientation_labels(actions, rules),
    }


# ----------------------------------------------------------------------------- action head

def action_head_labels(chunks: np.ndarray, rules: LabelRules = LabelRules()) -> dict[str, np.ndarray]:
    """The policy's labels at every frame of one episode, from its predicted chunks.

    chunks: ``[T, K, 7]``, the de-normalised chunk predicted at each frame t. Returns one
    ``[T]`` array per axis (NO_LABEL where a rule cannot be applied: a zero translation, or an
    orientation window running past the episode's end).
    """
    c = np.asarray(chunks, dtype=np.float64)
    if c.ndim != 3 or c.shape[2] != 7:
        raise ValueError(f"predicted chunks must be [T, K, 7] (got shape {c.shape})")
    T, K = c.shape[:2]
    direction = dominant_direction(c[:, : min(K, rules.consistency_k + 1), :3].mean(axis=1))
    grasp = 1 - openness(c[:, 0, 6], rules.gripper_theta)
    t_end = last_transition(c[:, 0, 6], rules.gripper_theta)
    frames = np.arange(T)
    completion = np.zeros(T, np.int64) if t_end is None else (frames >= t_end).astype(np.int64)
    W = rules.orientation_window
    orientation = np.full(T, NO_LABEL, np.int64)
    if K >= W:
        cls, _ = orientation_class(_window_rotation(c[:, :W, 3:6], rules), rules)
        orientation[:] = cls
    elif T >= W:
        windows = np.stack([c[t: t + W, 0, 3:6] for t in range(T - W + 1)])
        cls, _ = orientation_class(_window_rotation(windows, rules), rules)
        orientation[: T - W + 1] = cls
    return {"direction": direction, "task_completion": completion, "grasp": grasp, "orientation": orientation}


def chunk_direction(chunk: np.ndarray, rules: LabelRules = LabelRules()) -> int:
    """The action head's direction label of a single ``[K, 7]`` chunk (used on rollouts)."""
    c = np.asarray(chunk, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 7:
        raise ValueError(f"a chunk must be [K, 7] (got shape {c.shape})")
    return int(dominant_direction(c[: rules.consistency_k + 1, :3].mean(axis=0)))


# ----------------------------------------------------------------------------- questions / answers

def question(axis: str, task: str, templates: dict[str, str] | None = None) -> str:
    """The templated question of `axis` about the robot doing `task` (its instruction).

    `templates` overrides the defaults per axis (e.g. phrasing a VLM was pretrained on); a
    template may use ``{task}``.
    """
    if axis not in QUESTIONS:
        raise ValueError(f"unknown diagnostic axis '{axis}'; choose from {AXES}")
    tpl = (templates or {}).get(axis) or QUESTIONS[axis]
    try:
        return tpl.format(task=task.strip().rstrip("."))
    except (KeyError, IndexError) as e:
        raise ValueError(f"diagnostic question template for '{axis}' has an unknown placeholder {e}; "
                         "only {task} is filled in") from e


_WORDS = re.compile(r"[a-z]+")
_SYNONYMS = {
    "direction": {"forward": 0, "forwards": 0, "backward": 1, "backwards": 1, "back": 1,
                  "left": 2, "right": 3, "up": 4, "upward": 4, "upwards": 4,
                  "down": 5, "downward": 5, "downwards": 5},
    "task_completion": {"no": 0, "yes": 1},
    "grasp": {"open": 0, "opened": 0, "closed": 1, "close": 1},
}


def parse_answer(axis: str, text: str) -> int:
    """Class id of a generated answer: the first label word it contains; NO_LABEL if none."""
    if axis not in CLASSES:
        raise ValueError(f"unknown diagnostic axis '{axis}'; choose from {AXES}")
    words = _WORDS.findall(text.lower().replace("_", " ").replace("-", " ").replace("counter clockwise", "counterclockwise")
                           .replace("anti clockwise", "counterclockwise").replace("anticlockwise", "counterclockwise"))
    if axis != "orientation":
        table = _SYNONYMS[axis]
        return next((table[w] for w in words if w in table), NO_LABEL)
    for i, w in enumerate(words):
        nxt = words[i + 1] if i + 1 < len(words) else ""
        if w == "none" or (w == "no" and nxt in ("rotation", "rotate")):
            return 0
        if w == "roll" and nxt in ("cw", "clockwise"):
            return 1
        if w == "roll" and nxt in ("ccw", "counterclockwise"):
            return 2
        if w == "pitch" and nxt in ("up", "down"):
            return 3 if nxt == "up" else 4
        if w == "yaw" and nxt in ("left", "right"):
            return 5 if nxt == "left" else 6
    return NO_LABEL
