"""The perturbation contract (docs/design.md §7.6), shared by the tabletop and Meta-World adapters.

A `Perturbation(level, seed)` of one axis has up to five hooks, called by the env adapter in this
order each episode:

1. `apply_scene(scene, rng)`        before the scene is built (H1's SceneSpec or Meta-World's task);
2. `apply_instruction(text, rng)`   the instruction the policy reads;
3. `apply_model(ctx, rng)`          once at reset, after the init state is set: MuJoCo model/qpos edits;
4. `apply_step(image, t, rng)`      every step, on the third-person frame (pixel effects);
5. `restore(ctx)`                   puts back every model array the episode touched.

Level 0 is the identity for every hook (no rng draws, no writes): bit-identical to the clean env.
Each hook records the concrete parameters it sampled in `self.params` (logged per episode).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar

import mujoco
import numpy as np

MAX_LEVEL = 5


@dataclass
class SimContext:
    """Handles an adapter gives the model hooks. Names refer to MuJoCo objects of the built scene."""

    model: Any  # mujoco.MjModel
    data: Any  # mujoco.MjData
    front_camera: str  # the third-person camera the policy sees
    wrist_camera: str | None = None
    workspace_center: tuple[float, float, float] = (0.0, 0.0, 0.8)  # camera orbit pivot
    table_geoms: tuple[str, ...] = ()  # geoms whose material is the "background" (table top, walls, floor)
    target_body: str | None = None
    object_bodies: tuple[str, ...] = ()  # every movable object, target included
    robot_joints: tuple[str, ...] = ()  # arm joints (robot_init)
    upload_texture: Callable[[int], None] | None = None  # mjr_uploadTexture on the live render context
    forward: Callable[[], None] | None = None  # mj_forward, plus whatever the adapter must refresh
    on_robot_qpos_changed: Callable[[], None] | None = None  # e.g. reset the controller's nullspace target
    extra: dict[str, Any] = field(default_factory=dict)

    def run_forward(self) -> None:
        if self.forward is not None:
            self.forward()
        else:
            import mujoco

            mujoco.mj_forward(self.model, self.data)


@dataclass
class EpisodeSpec:
    """One episode of one cell. `seed` fixes the clean scene, shared by every cell (paired design)."""

    suite: str
    axis: str
    level: int
    episode: int
    seed: int
    options: dict[str, Any] = field(default_factory=dict)
    record_video: bool = False


class PerturbationError(ValueError):
    """Bad axis/level, or a perturbation that cannot apply to this env."""


class Perturbation:
    """Base class: subclasses override the `_hook` methods they need and set `axis`."""

    axis: ClassVar[str] = ""
    hooks: ClassVar[frozenset[str]] = frozenset()  # which of scene/instruction/model/step it uses

    def __init__(self, level: int, seed: int = 0, **options: Any):
        if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or not 0 <= int(level) <= MAX_LEVEL:
            raise PerturbationError(
                f"{self.axis}: level must be an integer in 0..{MAX_LEVEL}, got {level!r}"
            )
        self.level = int(level)
        self.seed = int(seed)
        self.options = options
        self.params: dict[str, Any] = {}
        self._saved: list[tuple[Any, str, Any, np.ndarray]] = []  # (owner, attr, index, copy)

    # ---- public hooks: identity at level 0 ---------------------------------------------------
    def begin_episode(self) -> None:
        self.params = {}

    def apply_scene(self, scene: Any, rng: np.random.Generator) -> Any:
        return scene if self.level == 0 or "scene" not in self.hooks else self._scene(scene, rng)

    def apply_instruction(self, text: str, rng: np.random.Generator, scene: Any = None) -> str:
        if self.level == 0 or "instruction" not in self.hooks:
            return text
        out = self._instruction(text, rng, scene)
        self.params.setdefault("instruction", out)
        return out

    def apply_model(self, ctx: SimContext, rng: np.random.Generator) -> None:
        if self.level == 0 or "model" not in self.hooks:
            return
        self._model(ctx, rng)
        ctx.run_forward()  # camera/light/qpos edits are stale until mj_forward (§5.6)

    def apply_step(self, image: np.ndarray, t: int, rng: np.random.Generator) -> np.ndarray:
        if self.level == 0 or "step" not in self.hooks:
            return image
        return self._step(image, t, rng)

    def restore(self, ctx: SimContext | None = None) -> None:
        """Write back every saved array (only into the model it was saved from)."""
        for owner, attr, index, value in reversed(self._saved):
            arr = getattr(owner, attr)
            if index is None:
                arr[...] = value
            else:
                arr[index] = value
        self._saved.clear()
        if ctx is not None:
            ctx.run_forward()

    # ---- helpers for subclasses --------------------------------------------------------------
    def save(self, owner: Any, attr: str, index: Any = None) -> None:
        """Save `owner.attr[index]` on first touch (robosuite's save_default_domain idea)."""
        for o, a, i, _ in self._saved:
            if o is owner and a == attr and _same_index(i, index):
                return
        arr = getattr(owner, attr)
        self._saved.append((owner, attr, index, np.array(arr if index is None else arr[index], copy=True)))

    # ---- subclass hooks ---------------------------------------------------------------------
    def _scene(self, scene: Any, rng: np.random.Generator) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError

    def _instruction(self, text: str, rng: np.random.Generator, scene: Any) -> str:  # pragma: no cover
        raise NotImplementedError

    def _model(self, ctx: SimContext, rng: np.random.Generator) -> None:  # pragma: no cover
        raise NotImplementedError

    def _step(self, image: np.ndarray, t: int, rng: np.random.Generator) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}(axis={self.axis!r}, level={self.level}, seed={self.seed})"


def _same_index(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return np.array_equal(np.asarray(a), np.asarray(b))


def episode_rng(seed: int, axis: str, episode: int) -> np.random.Generator:
    """The rng of one (axis, episode): independent of other axes, reproducible."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, _stable_hash(axis), int(episode)])


def _stable_hash(s: str) -> int:
    import zlib

    return zlib.crc32(s.encode())


def unit_sphere(rng: np.random.Generator, dim: int) -> np.ndarray:
    v = rng.normal(size=dim)
    return v / max(np.linalg.norm(v), 1e-12)


# Quaternions are MuJoCo's (w, x, y, z); the arithmetic is MuJoCo's own (mju_*), wrapped to return arrays.
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b."""
    out = np.empty(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return out


def quat_conj(q: np.ndarray) -> np.ndarray:
    """The conjugate (the inverse of a unit quaternion)."""
    out = np.empty(4)
    mujoco.mju_negQuat(out, np.asarray(q, dtype=float))
    return out


def axis_angle_quat(axis: np.ndarray, angle: float) -> np.ndarray:
    """The rotation by `angle` radians about `axis` (normalised here)."""
    axis = np.asarray(axis, dtype=float)
    out = np.empty(4)
    mujoco.mju_axisAngle2Quat(out, axis / np.linalg.norm(axis), float(angle))
    return out


def rotate_vec(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q."""
    out = np.empty(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, dtype=float), np.asarray(q, dtype=float))
    return out
