"""TabletopEnv: the embedded world in the project's conventions (docs/design.md §4).

Action (7): [dx, dy, dz, droll, dpitch, dyaw, gripper] in the robot base frame (= world axes here:
the Panda base sits at x=-0.56 facing +x), translation/rotation in robosuite OSC_POSE normalised
units in [-1, 1] (1 = 5 cm / 0.5 rad per step), gripper in [0, 1] with 1 = closed; robosuite gets
gripper 2g-1 (-1 opens, +1 closes; its Panda gripper integrates the sign, so 0.5 holds).
Proprio (8): eef position, eef orientation as axis-angle, the two finger joint positions.

Success: the target object's centre lies within the target plate's radius (xy), the object touches
the plate, and its bottom is at most 2 cm above the plate top (resting, not carried). The gripper
may be open or closed.
"""

from __future__ import annotations

from collections.abc import Iterator, MutableMapping
from dataclasses import dataclass

import mujoco
import numpy as np
from robosuite.utils.transform_utils import quat2axisangle  # LIBERO's state convention

from ..rendering import close_renderer, open_renderer, renderer_is_open
from .objects import HIDDEN_GROUP, VISIBLE_GROUP
from .scene import PLATE_HALF_THICKNESS, PLATE_RADIUS, TABLE_TOP_Z, SceneSpec, sample_scene
from .task import FRONT_CAMERA, WRIST_CAMERA, TabletopTask

CAMERA_NAMES = {"front": FRONT_CAMERA, "wrist": WRIST_CAMERA}
SUCCESS_MAX_LIFT = 0.02
ARM_RGBA = (0.85, 0.85, 0.88, 1.0)
# Instance labels of `TabletopEnv.render_segmentation`: 0 is table/floor/arm, object slot k is k + 1,
# plate j is SEG_PLATE + j, the gripper is SEG_GRIPPER.
SEG_PLATE, SEG_GRIPPER = 200, 250
HAND_RGBA = (0.25, 0.25, 0.28, 1.0)


@dataclass
class TabletopConfig:
    image_size: int = 64
    n_objects: tuple[int, int] = (3, 4)  # inclusive range drawn per scene
    n_plates: int = 1
    max_steps: int = 150
    control_freq: int = 20
    light_robot: bool = True  # hide the Panda's 180k-triangle meshes, show its collision hulls
    split: str = "train"
    cameras: tuple[str, ...] = ("front", "wrist")
    max_objects: int = 8  # object slots in the model (scenes may hold up to this many)
    physics_dt: float = 0.002  # MuJoCo timestep; 1/control_freq must be a multiple of it
    # True: an observation's frames are rendered when first read (LazyFrames), so a rollout that replans
    # every few steps skips the frames in between; reading them after the env moved on raises. False
    # (collection, and code that keeps observations): every step renders its frames.
    lazy_frames: bool = False

    def __post_init__(self):
        self.n_objects = tuple(int(v) for v in self.n_objects)
        self.cameras = tuple(self.cameras)
        if len(self.n_objects) != 2 or not 1 <= self.n_objects[0] <= self.n_objects[1]:
            raise ValueError(f"n_objects must be an inclusive range (lo, hi) with 1 <= lo <= hi, got {self.n_objects}")
        if self.n_objects[1] > self.max_objects:
            raise ValueError(f"n_objects upper bound {self.n_objects[1]} exceeds max_objects={self.max_objects}")
        if self.image_size < 8:
            raise ValueError(f"image_size must be >= 8, got {self.image_size}")
        if self.max_steps < 1 or self.control_freq < 1:
            raise ValueError("max_steps and control_freq must be positive")
        if self.split not in ("train", "heldout"):
            raise ValueError(f"split must be 'train' or 'heldout', got {self.split!r}")
        bad = [c for c in self.cameras if c not in CAMERA_NAMES]
        if bad:
            raise ValueError(f"unknown cameras {bad}; choose from {tuple(CAMERA_NAMES)}")


class LazyFrames(MutableMapping):
    """One observation's camera frames, rendered when first read.

    With `TabletopConfig.lazy_frames` (the benchmark envs'). A policy that executes part of a chunk
    before asking again (`eval.replan_every: 4`) never looks at the observations in between, and the
    two renders of each are a third of an env step here (light look, 128 px: ~19 ms physics, ~4-5 ms
    per camera). The frames show the state the observation was made in, so they must be read before
    the env steps or resets again: reading them later raises rather than handing back another state's
    pixels. Pickled, they go as a plain dict.
    """

    def __init__(self, env: "TabletopEnv", serial: int):
        self._env: TabletopEnv | None = env
        self._serial = serial
        self._keys = tuple(env.camera_names)
        self._frames: dict[str, np.ndarray] | None = None

    def _load(self) -> dict[str, np.ndarray]:
        if self._frames is None:
            if self._env._serial != self._serial:
                raise RuntimeError("an observation's images were first read after the env had stepped or reset: they "
                                   "would show a later state. Read obs.images before the next env.step/reset (or "
                                   "keep a copy: dict(obs.images)).")
            self._frames, self._env = self._env.render(), None
        return self._frames

    def __getitem__(self, key: str) -> np.ndarray:
        if key not in self:
            raise KeyError(key)
        return self._load()[key]

    def __setitem__(self, key: str, value: np.ndarray) -> None:
        self._load()[key] = value

    def __delitem__(self, key: str) -> None:
        del self._load()[key]

    def __contains__(self, key: object) -> bool:  # which cameras there are needs no render
        return key in (self._keys if self._frames is None else self._frames)

    def __iter__(self) -> Iterator[str]:
        return iter(tuple(self._keys if self._frames is None else self._frames))

    def __len__(self) -> int:
        return len(self._keys if self._frames is None else self._frames)

    def __reduce__(self):
        return dict, (dict(self._load()),)

    def __repr__(self) -> str:
        return f"LazyFrames({list(self)}, {'rendered' if self._frames is not None else 'not rendered yet'})"


@dataclass
class Observation:
    images: MutableMapping[str, np.ndarray]  # camera -> uint8 [H, W, 3], upright (LazyFrames from TabletopEnv)
    proprio: np.ndarray  # float32 [8]: eef pos (3), eef axis-angle (3), finger qpos (2)
    instruction: str


class TabletopEnv:
    def __init__(self, cfg: TabletopConfig | None = None):
        import robosuite

        self.cfg = cfg = cfg or TabletopConfig()
        controller = robosuite.load_controller_config(default_controller="OSC_POSE")
        self.task = TabletopTask(
            n_slots=cfg.max_objects,
            n_plates=max(cfg.n_plates, 3),
            control_freq=cfg.control_freq,
            horizon=cfg.max_steps + 10_000,
            controller_config=controller,
            physics_dt=cfg.physics_dt,
        )
        self.sim = self.task.sim
        self.model: mujoco.MjModel = self.sim.model._model
        self.data: mujoco.MjData = self.sim.data._data
        self.camera_names = {c: CAMERA_NAMES[c] for c in cfg.cameras}
        self._grip_geoms = self._robot_geoms(prefix="gripper0_", group=0)
        if cfg.light_robot:
            self._use_light_robot_look()
        self.model.vis.quality.offsamples = 0  # no multisampling: OSMesa renders on the CPU
        self._renderer = open_renderer(self.model, cfg.image_size, cfg.image_size)
        self._vopt = mujoco.MjvOption()
        self._vopt.geomgroup[:] = 0
        self._vopt.geomgroup[VISIBLE_GROUP] = 1
        self._vopt.geomgroup[2] = 1
        self.scene: SceneSpec | None = None
        self.instruction: str = ""
        self.t = 0
        self._serial = 0  # counts resets and steps: a LazyFrames made before the last one may not render
        self._rs_obs: dict | None = None

    # -- looks -------------------------------------------------------------------------------
    def _robot_geoms(self, prefix: str, group: int) -> list[int]:
        m = self.model
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or "" for g in range(m.ngeom)]
        return [g for g, n in enumerate(names) if n.startswith(prefix) and m.geom_group[g] == group]

    def _use_light_robot_look(self) -> None:
        """Swap the visual meshes for the collision hulls (a few thousand triangles)."""
        m = self.model
        for prefix in ("robot0_", "gripper0_", "mount0_"):
            for g in self._robot_geoms(prefix, group=1):
                m.geom_group[g] = HIDDEN_GROUP
            for g in self._robot_geoms(prefix, group=0):
                m.geom_group[g] = VISIBLE_GROUP
                m.geom_rgba[g] = ARM_RGBA if prefix != "gripper0_" else HAND_RGBA
        m.mat_reflectance[:] = 0.0  # the floor's reflection is a second render pass

    # -- episode -----------------------------------------------------------------------------
    def reset(self, seed: int, scene: SceneSpec | None = None) -> Observation:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise TypeError(f"reset(seed) needs an int seed, got {type(seed).__name__}")
        if scene is None:
            scene = sample_scene(int(seed), split=self.cfg.split, n_objects=self.cfg.n_objects, n_plates=self.cfg.n_plates)
        self.scene = scene
        self.instruction = scene.instruction
        self.task.set_scene(scene)
        self._rs_obs = self.task.reset()
        self.t = 0
        return self._observe()

    def step(self, action) -> tuple[Observation, bool, bool, dict]:
        if self.scene is None:
            raise RuntimeError("call reset(seed) before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 7 finite numbers [dx, dy, dz, droll, dpitch, dyaw, gripper], got {action!r}")
        rs = np.empty(7)
        rs[:6] = np.clip(a[:6], -1.0, 1.0)
        rs[6] = 2.0 * float(np.clip(a[6], 0.0, 1.0)) - 1.0
        self._rs_obs, _, _, _ = self.task.step(rs)
        self.t += 1
        success = self.is_success()
        done = success or self.t >= self.cfg.max_steps
        return self._observe(), success, done, {"step": self.t, "success": success}

    def close(self) -> None:
        self._close_renderer()
        self.task.close()

    def _close_renderer(self, _is_open=renderer_is_open, _close=close_renderer) -> None:
        # The helpers are bound as defaults: __del__ may run during interpreter teardown, when the module's
        # globals are already None; the renderer was closed at exit then (sim/rendering.py), and nothing runs.
        r = getattr(self, "_renderer", None)
        if r is not None and _is_open(r):
            _close(r)
        self._renderer = None

    def __del__(self) -> None:
        # an env dropped without close() must not take a newer env's frames with it (sim/rendering.py)
        self._close_renderer()

    # -- observation -------------------------------------------------------------------------
    def render(self) -> dict[str, np.ndarray]:
        """Re-render the cameras for the current state (after any model edit)."""
        out = {}
        for key, cam in self.camera_names.items():
            self._renderer.update_scene(self.data, camera=cam, scene_option=self._vopt)
            out[key] = self._renderer.render().copy()
        return out

    def render_segmentation(self) -> dict[str, np.ndarray]:
        """Per-pixel instance labels (uint8 [H, W], the SEG_* convention) of each camera, aligned
        with `render()`: dense supervision for the tiny VLM's vision side."""
        m, b = self.model, self.bank
        lut = np.zeros(m.ngeom + 1, np.uint8)  # index -1 (no geom) -> 0
        for (i, _), ids in b.geoms.items():
            lut[ids] = i + 1
        lut[b.plate_geom] = SEG_PLATE + np.arange(b.n_plates)
        lut[self._grip_geoms] = SEG_GRIPPER
        out = {}
        self._renderer.enable_segmentation_rendering()
        try:
            for key, cam in self.camera_names.items():
                self._renderer.update_scene(self.data, camera=cam, scene_option=self._vopt)
                seg = self._renderer.render()
                ids = np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
                out[key] = lut[ids]
        finally:
            self._renderer.disable_segmentation_rendering()
        return out

    def proprio(self) -> np.ndarray:
        o = self._rs_obs
        return np.concatenate(
            [o["robot0_eef_pos"], quat2axisangle(np.asarray(o["robot0_eef_quat"])), o["robot0_gripper_qpos"]]
        ).astype(np.float32)

    def _observe(self) -> Observation:
        self._serial += 1
        images = LazyFrames(self, self._serial) if self.cfg.lazy_frames else self.render()
        return Observation(images=images, proprio=self.proprio(), instruction=self.instruction)

    # -- state queries (expert, success, perturbation wrappers) ------------------------------
    @property
    def bank(self):
        return self.task.bank

    @property
    def eef_pos(self) -> np.ndarray:
        return self.data.site_xpos[self.task.robots[0].eef_site_id].copy()

    @property
    def eef_rot(self) -> np.ndarray:
        return self.data.site_xmat[self.task.robots[0].eef_site_id].reshape(3, 3).copy()

    def object_pos(self, i: int) -> np.ndarray:
        return self.bank.object_pos(self.data, i)

    def object_quat(self, i: int) -> np.ndarray:
        return self.bank.object_quat(self.data, i)

    def plate_pos(self, j: int) -> np.ndarray:
        return self.data.xpos[self.bank.plate_body[j]].copy()

    def _touching(self, geoms_a: set[int], geoms_b: set[int]) -> bool:
        d = self.data
        for c in d.contact[: d.ncon]:
            if (c.geom1 in geoms_a and c.geom2 in geoms_b) or (c.geom2 in geoms_a and c.geom1 in geoms_b):
                return True
        return False

    def is_success(self) -> bool:
        s = self.scene
        if s is None:
            return False
        obj = s.objects[s.target]
        p = self.object_pos(s.target)
        plate = self.plate_pos(s.target_plate)
        if np.hypot(*(p[:2] - plate[:2])) > PLATE_RADIUS:
            return False
        plate_top = TABLE_TOP_Z + 2 * PLATE_HALF_THICKNESS
        if p[2] - obj.height / 2 > plate_top + SUCCESS_MAX_LIFT:
            return False
        return self._touching(set(self.bank.active_geoms(s.target)), {self.bank.plate_geom[s.target_plate]})

    def joint_offsets_for_gripper(self, pos, yaw: float, tol: float = 1e-4, iters: int = 100) -> np.ndarray:
        """[7] joint offsets from the home pose (a SceneSpec's `robot_noise`) that put the grip site at `pos`
        (world, m) pointing straight down with its finger-closing axis at `yaw`: damped least squares on a
        scratch copy of the model's state (nothing in the env moves). Raises when it does not get there."""
        m, d = self.model, mujoco.MjData(self.model)
        robot = self.task.robots[0]
        home = self.task.home_qpos  # raises before the first reset
        qi, vi = np.asarray(robot._ref_joint_pos_indexes), np.asarray(robot._ref_joint_vel_indexes)
        d.qpos[qi] = home
        x = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        z = np.array([0.0, 0.0, -1.0])
        goal_rot = np.stack([x, np.cross(z, x), z], axis=1)
        site, jp, jr = robot.eef_site_id, np.zeros((3, m.nv)), np.zeros((3, m.nv))
        goal = np.asarray(pos, float)
        for _ in range(int(iters)):
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            ep = goal - d.site_xpos[site]
            q, er = np.zeros(4), np.zeros(3)
            mujoco.mju_mat2Quat(q, (goal_rot @ d.site_xmat[site].reshape(3, 3).T).flatten())
            mujoco.mju_quat2Vel(er, q, 1.0)
            if np.linalg.norm(ep) < tol and np.linalg.norm(er) < 10 * tol:
                return d.qpos[qi] - home
            mujoco.mj_jacSite(m, d, jp, jr, site)
            J = np.concatenate([jp[:, vi], jr[:, vi]])
            d.qpos[qi] += J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(6), np.concatenate([ep, er]))
            lo, hi = m.jnt_range[robot._ref_joint_indexes].T
            d.qpos[qi] = np.clip(d.qpos[qi], lo, hi)
        raise ValueError(f"the arm cannot put its gripper at {np.round(goal, 3).tolist()} with yaw {yaw:.2f} "
                         f"(inverse kinematics {np.linalg.norm(ep) * 100:.1f} cm off after {iters} iterations)")

    def gripper_touching(self, i: int) -> bool:
        return self._touching(set(self.bank.active_geoms(i)), set(self._grip_geoms))
