"""Object slots and plates: built once into the MJCF, reconfigured in place for every scene.

Recompiling the Panda model per scene costs seconds (mesh processing), so the model holds a
fixed number of *slots*. A slot is one free body that carries the geoms of every shape; a scene
switches on the geoms of one shape (collision + visibility), colours and scales them, and sets the
body's mass and inertia to that shape's. Unused slots are hidden, collide with nothing and float
under the table through gravity compensation. Plates are static bodies moved by `body_pos`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import mujoco
import numpy as np

from .scene import PLATE_HALF_THICKNESS, PLATE_RADIUS, TABLE_TOP_Z, SceneSpec
from .vocabulary import COLOUR_RGBA, PLATE_RGBA, SHAPES

VISIBLE_GROUP = 1  # robosuite's visual group; rendered
HIDDEN_GROUP = 5  # not rendered by our scene option
OBJECT_DENSITY = 300.0  # kg/m^3: light, hollow-ish household objects


@dataclass(frozen=True)
class Part:
    type: str  # MJCF geom type
    size: tuple[float, ...]
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0


def _bowl_parts() -> list[Part]:
    # thick walls: a finger squeezing a thin wall can tunnel through it and hook the bowl
    n, r, half_t, half_h = 12, 0.025, 0.006, 0.016
    parts = [Part("cylinder", (0.031, 0.003), (0.0, 0.0, -half_h + 0.003))]
    for k in range(n):
        a = 2 * math.pi * k / n
        parts.append(Part("box", (half_t, 0.0075, half_h), (r * math.cos(a), r * math.sin(a), 0.0), a))
    return parts


# Every shape centred on its body origin, so the resting body z is TABLE_TOP_Z + height / 2.
SHAPE_PARTS: dict[str, list[Part]] = {
    "mug": [
        Part("cylinder", (0.024, 0.03)),
        Part("box", (0.004, 0.005, 0.016), (0.038, 0.0, 0.0)),
        Part("box", (0.008, 0.005, 0.0035), (0.030, 0.0, 0.0125)),
        Part("box", (0.008, 0.005, 0.0035), (0.030, 0.0, -0.0125)),
    ],
    "cube": [Part("box", (0.022, 0.022, 0.022))],
    "bowl": _bowl_parts(),
    "can": [Part("cylinder", (0.022, 0.04))],
    "ball": [Part("sphere", (0.024,))],
}
assert set(SHAPE_PARTS) == set(SHAPES)


def _geom_xml(name: str, p: Part) -> str:
    q = (math.cos(p.yaw / 2), 0.0, 0.0, math.sin(p.yaw / 2))
    extra = ' condim="6" friction="1 0.01 0.002"' if p.type == "sphere" else ' condim="4" friction="1.2 0.01 0.001"'
    return (
        f'<geom name="{name}" type="{p.type}" size="{" ".join(f"{s:.5f}" for s in p.size)}" '
        f'pos="{p.pos[0]:.5f} {p.pos[1]:.5f} {p.pos[2]:.5f}" quat="{q[0]:.6f} 0 0 {q[3]:.6f}" '
        f'density="{OBJECT_DENSITY}" group="0" rgba="1 1 1 1" solref="0.005 1" solimp="0.95 0.99 0.001"{extra}/>'  # group 0: robosuite computes inertia from group 0 only
    )


def slot_xml(i: int) -> str:
    geoms = "".join(_geom_xml(f"obj{i}_{s}_{k}", p) for s in SHAPES for k, p in enumerate(SHAPE_PARTS[s]))
    # gravcomp must be non-zero at compile time for MuJoCo to evaluate it at all (m.ngravcomp).
    return f'<body name="obj{i}" pos="{0.3 * i:.2f} 0 0.2" gravcomp="1"><freejoint name="obj{i}_joint"/>{geoms}</body>'


def plate_xml(j: int) -> str:
    return (
        f'<body name="plate{j}" pos="{0.3 * j:.2f} 0 -0.5"><geom name="plate{j}_geom" type="cylinder" '
        f'size="{PLATE_RADIUS} {PLATE_HALF_THICKNESS}" group="{VISIBLE_GROUP}" rgba="0.6 0.6 0.6 1" '
        f'friction="1 0.005 0.0001" solref="0.01 1"/></body>'
    )


@lru_cache(maxsize=None)
def shape_inertia(shape: str) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """(mass, diag inertia, ipos, iquat) of a shape at scale 1, from a one-body model."""
    geoms = "".join(_geom_xml(f"g{k}", p) for k, p in enumerate(SHAPE_PARTS[shape]))
    m = mujoco.MjModel.from_xml_string(f'<mujoco><worldbody><body name="b"><freejoint/>{geoms}</body></worldbody></mujoco>')
    b = m.body("b").id
    return float(m.body_mass[b]), m.body_inertia[b].copy(), m.body_ipos[b].copy(), m.body_iquat[b].copy()


class SlotBank:
    """Runtime handles on the slots and plates of a compiled model."""

    def __init__(self, model: mujoco.MjModel, n_slots: int, n_plates: int):
        self.m = model
        self.n_slots, self.n_plates = n_slots, n_plates
        self.body = [model.body(f"obj{i}").id for i in range(n_slots)]
        self.qadr = [int(model.jnt_qposadr[model.joint(f"obj{i}_joint").id]) for i in range(n_slots)]
        self.dadr = [int(model.jnt_dofadr[model.joint(f"obj{i}_joint").id]) for i in range(n_slots)]
        self.geoms = {
            (i, s): [model.geom(f"obj{i}_{s}_{k}").id for k in range(len(SHAPE_PARTS[s]))]
            for i in range(n_slots)
            for s in SHAPES
        }
        all_ids = [g for ids in self.geoms.values() for g in ids]
        # scale-1 geometry, copied before any scene rescales it
        self._size0 = {g: model.geom_size[g].copy() for g in all_ids}
        self._pos0 = {g: model.geom_pos[g].copy() for g in all_ids}
        self._rbound0 = {g: float(model.geom_rbound[g]) for g in all_ids}
        self._aabb0 = {g: model.geom_aabb[g].copy() for g in all_ids}
        # the compiled inertial properties, restored on a parked slot: left at the last scene's object, they
        # entered mj_setConst's model statistics (mean inertia, which scales the solver's tolerance), so an
        # episode's physics depended on the scenes the env had run before (up to 8e-6 in the expert's actions)
        self._inertial0 = {b: (float(model.body_mass[b]), model.body_inertia[b].copy(), model.body_ipos[b].copy(),
                               model.body_iquat[b].copy()) for b in self.body}
        self.plate_body = [model.body(f"plate{j}").id for j in range(n_plates)]
        self.plate_geom = [model.geom(f"plate{j}_geom").id for j in range(n_plates)]
        self.active_shape: list[str | None] = [None] * n_slots
        self._scratch = mujoco.MjData(model)  # for mj_setConst, which overwrites the data it is given

    def _set_geom(self, g: int, on: bool, rgba=None, scale: float = 1.0):
        m = self.m
        m.geom_contype[g] = m.geom_conaffinity[g] = 1 if on else 0
        m.geom_group[g] = VISIBLE_GROUP if on else HIDDEN_GROUP
        if rgba is not None:
            m.geom_rgba[g] = rgba
        m.geom_size[g] = self._size0[g] * scale
        m.geom_pos[g] = self._pos0[g] * scale
        m.geom_rbound[g] = self._rbound0[g] * scale
        m.geom_aabb[g] = self._aabb0[g] * scale

    def configure(self, scene: SceneSpec, data: mujoco.MjData) -> None:
        """Apply a scene's objects and plates to the model and place them in `data` (at rest)."""
        if len(scene.objects) > self.n_slots:
            raise ValueError(
                f"scene has {len(scene.objects)} objects but the env was built with {self.n_slots} slots; "
                "raise TabletopConfig.max_objects"
            )
        if len(scene.plates) > self.n_plates:
            raise ValueError(f"scene has {len(scene.plates)} plates but the env has {self.n_plates} plate slots")
        m = self.m
        for i in range(self.n_slots):
            obj = scene.objects[i] if i < len(scene.objects) else None
            for s in SHAPES:
                on = obj is not None and obj.shape == s
                for g in self.geoms[(i, s)]:
                    self._set_geom(g, on, COLOUR_RGBA[obj.colour] if on else None, obj.scale if on else 1.0)
            b, qa, da = self.body[i], self.qadr[i], self.dadr[i]
            data.qvel[da : da + 6] = 0.0
            if obj is None:
                self.active_shape[i] = None
                m.body_gravcomp[b] = 1.0
                m.body_mass[b], m.body_inertia[b], m.body_ipos[b], m.body_iquat[b] = self._inertial0[b]
                data.qpos[qa : qa + 7] = (0.3 * i, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0)  # parked under the table
                continue
            self.active_shape[i] = obj.shape
            mass, inertia, ipos, iquat = shape_inertia(obj.shape)
            k = obj.scale
            m.body_gravcomp[b] = 0.0
            m.body_mass[b] = mass * k**3
            m.body_inertia[b] = inertia * k**5
            m.body_ipos[b] = ipos * k
            m.body_iquat[b] = iquat
            # an object whose centre lies on a plate starts resting on it (VQA "on" scenes, wrappers)
            on_plate = any(math.hypot(obj.xy[0] - p.xy[0], obj.xy[1] - p.xy[1]) < PLATE_RADIUS for p in scene.plates)
            z = TABLE_TOP_Z + (2 * PLATE_HALF_THICKNESS if on_plate else 0.0) + obj.height / 2 + 0.001
            data.qpos[qa : qa + 7] = (obj.xy[0], obj.xy[1], z, math.cos(obj.yaw / 2), 0.0, 0.0, math.sin(obj.yaw / 2))
        for j in range(self.n_plates):
            g, b = self.plate_geom[j], self.plate_body[j]
            if j < len(scene.plates):
                p = scene.plates[j]
                m.body_pos[b] = (p.xy[0], p.xy[1], TABLE_TOP_Z + PLATE_HALF_THICKNESS)
                m.geom_rgba[g] = PLATE_RGBA[p.colour]
                m.geom_group[g] = VISIBLE_GROUP
                m.geom_contype[g] = m.geom_conaffinity[g] = 1
            else:
                m.body_pos[b] = (0.3 * j, 0.0, -0.5)
                m.geom_group[g] = HIDDEN_GROUP
                m.geom_contype[g] = m.geom_conaffinity[g] = 0
        # masses changed: refresh the derived constants (invweight0 sets contact softness), from a scratch
        # state that no earlier call left anything in
        mujoco.mj_resetData(m, self._scratch)
        mujoco.mj_setConst(m, self._scratch)

    def object_pos(self, data: mujoco.MjData, i: int) -> np.ndarray:
        return data.xpos[self.body[i]].copy()

    def object_quat(self, data: mujoco.MjData, i: int) -> np.ndarray:
        return data.xquat[self.body[i]].copy()

    def active_geoms(self, i: int) -> list[int]:
        s = self.active_shape[i]
        return [] if s is None else self.geoms[(i, s)]
