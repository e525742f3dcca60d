"""The robosuite task behind TabletopEnv: a Panda at a table with object slots and plates."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import mujoco
import numpy as np
from robosuite.environments.manipulation.single_arm_env import SingleArmEnv
from robosuite.models.arenas import TableArena
from robosuite.models.tasks import ManipulationTask

from .objects import SlotBank, plate_xml, slot_xml
from .scene import TABLE_TOP_Z, SceneSpec

FRONT_CAMERA = "front"
WRIST_CAMERA = "robot0_eye_in_hand"
# The front camera stands beyond the far edge of the table, looks back at the robot and down.
FRONT_CAMERA_POS = (0.50, 0.0, 1.35)
FRONT_CAMERA_TARGET = (-0.03, 0.0, TABLE_TOP_Z)
FRONT_CAMERA_FOVY = 42.0


def look_at_quat(pos, target) -> np.ndarray:
    """MuJoCo camera quaternion (w, x, y, z): the camera looks along -z, +y is image-up."""
    pos, target = np.asarray(pos, float), np.asarray(target, float)
    back = pos - target
    back /= np.linalg.norm(back)
    right = np.cross((0.0, 0.0, 1.0), back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    rot = np.stack([right, up, back], axis=1)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, rot.flatten())
    return q


class TabletopTask(SingleArmEnv):
    """robosuite env; scenes are applied in place (hard_reset=False), see objects.SlotBank."""

    def __init__(
        self, n_slots: int, n_plates: int, control_freq: int, horizon: int, controller_config: dict, physics_dt: float = 0.002
    ):
        self.n_slots, self.n_plates = n_slots, n_plates
        self.physics_dt = physics_dt
        self.table_full_size = (0.8, 0.8, 0.05)
        self.table_offset = np.array((0.0, 0.0, TABLE_TOP_Z))
        self.scene: SceneSpec | None = None
        self.bank: SlotBank | None = None
        super().__init__(
            robots="Panda",
            controller_configs=controller_config,
            initialization_noise=None,  # our scene carries its own seeded joint noise
            use_camera_obs=False,  # we render ourselves (TabletopEnv.render)
            has_renderer=False,
            has_offscreen_renderer=False,
            control_freq=control_freq,
            horizon=horizon,
            ignore_done=True,
            hard_reset=False,
        )

    def initialize_time(self, control_freq):
        super().initialize_time(control_freq)
        n = self.control_timestep / self.physics_dt
        if abs(n - round(n)) > 1e-6:
            raise ValueError(f"physics_dt={self.physics_dt} must divide the control period 1/{control_freq} s")
        self.model_timestep = self.physics_dt  # robosuite runs control_timestep / model_timestep substeps

    def _load_model(self):
        super()._load_model()
        robot = self.robots[0]
        robot.robot_model.set_base_xpos(robot.robot_model.base_xpos_offset["table"](self.table_full_size[0]))
        arena = TableArena(table_full_size=self.table_full_size, table_friction=(1.0, 5e-3, 1e-4), table_offset=self.table_offset)
        arena.set_origin([0, 0, 0])
        arena.set_camera(
            camera_name=FRONT_CAMERA,
            pos=FRONT_CAMERA_POS,
            quat=look_at_quat(FRONT_CAMERA_POS, FRONT_CAMERA_TARGET),
            camera_attribs={"fovy": str(FRONT_CAMERA_FOVY)},
        )
        self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot.robot_model])
        self.model.root.find("option").set("timestep", repr(self.physics_dt))
        for i in range(self.n_slots):
            self.model.worldbody.append(ET.fromstring(slot_xml(i)))
        for j in range(self.n_plates):
            self.model.worldbody.append(ET.fromstring(plate_xml(j)))

    def _setup_references(self):
        super()._setup_references()
        # robosuite re-runs this on every reset; the bank must keep its scale-1 geometry from the first
        if self.bank is None or self.bank.m is not self.sim.model._model:
            self.bank = SlotBank(self.sim.model._model, self.n_slots, self.n_plates)

    def set_scene(self, scene: SceneSpec) -> None:
        """Takes effect at the next reset()."""
        self.scene = scene

    @property
    def home_qpos(self) -> np.ndarray:
        """The arm's joint positions before a scene's `robot_noise` (known after the first reset)."""
        if not hasattr(self, "_base_init_qpos"):
            raise RuntimeError("reset the env once before reading the arm's home pose")
        return self._base_init_qpos.copy()

    def _reset_internal(self):
        robot = self.robots[0]
        if not hasattr(self, "_base_init_qpos"):
            self._base_init_qpos = np.array(robot.init_qpos, dtype=float)
        noise = np.asarray(self.scene.robot_noise, float) if self.scene is not None and self.scene.robot_noise else 0.0
        robot.init_qpos = self._base_init_qpos + noise
        super()._reset_internal()
        if self.scene is not None:
            self.bank.configure(self.scene, self.sim.data._data)

    def reward(self, action=None):
        return 0.0  # TabletopEnv reports success; robosuite's reward is unused

    def _check_success(self):
        return False
