"""Scripted waypoint expert: privileged state in, project-convention actions out.

Phases: approach (above the target, gripper turned to the grasp yaw) -> descend -> close ->
lift -> carry (above the plate) -> lower -> release -> retreat. Each phase moves the OSC goal
towards a waypoint with a proportional step; it advances when the waypoint is reached or after a
per-phase step budget, so an episode never stalls. Purely a function of the sim state (and of
`seed` when `aim_noise` > 0), hence deterministic for a given seed.

`aim_noise` (m, per axis): the approach first heads for a hover point off the target by a random
offset, and on reaching it corrects to above the true target before descending. A policy that reads
the target's position from pixels arrives off by its perception error (a few cm here) and descends
there; clean demos never show it a gripper hovering off the target, so it never learns to correct.
These demos do: the correction is labelled by the expert, and the wrist camera sees the offset.

Re-grasp: when the lift finds the target still on the table (the close missed it or it slipped out),
the expert opens, rises to the hover height and starts again from the approach (`MAX_REGRASPS`
times at most). `miss` (m) rehearses that: the first descent goes `miss` beside the target,
across the finger-closing axis (where closing fingers pass the object by rather than centre it),
so the close misses; `rehearsing_miss` is true until that close is over. A policy closes beside its
target when its locator is a couple of centimetres off, and demos that never miss never show it what
to do next; the steps after the planned miss do (data/collect.py records from there).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from .scene import PLATE_HALF_THICKNESS, TABLE_TOP_Z

POS_UNIT = 0.05  # metres per unit OSC translation action (robosuite's default output_max)
ROT_UNIT = 0.5  # radians per unit OSC rotation action
HOVER_Z = TABLE_TOP_Z + 0.11
CARRY_Z = TABLE_TOP_Z + 0.15
MUG_CLEAR = 0.9  # rad between the finger-closing axis and the mug handle
CARRY_SPEED = 0.7  # translation action limit while holding the object (fast carries let it slip)
ROT_SPEED = 0.6  # rotation action limit
# "reopen" follows a lift that left the target on the table; it hands back to "approach"
PHASES = ("approach", "descend", "close", "lift", "carry", "lower", "release", "retreat", "reopen")
MAX_REGRASPS = 2  # attempts after the first; the episode's horizon ends it anyway
# The lift has missed once the hand is this far above the grip height and the target's bottom has not
# left the table by LIFTED: a held object rises with the hand at once.
MISS_CHECK_RISE = 0.03
LIFTED = 0.01
AIM_BUDGET = 20  # extra approach steps for the correction when aim_noise > 0
BUDGET = {"approach": 30, "descend": 20, "close": 8, "lift": 20, "carry": 30, "lower": 20, "release": 6, "retreat": 200,
          "reopen": 15}


def _wrap(a: float, period: float) -> float:
    """a wrapped into [-period/2, period/2)."""
    return (a + period / 2) % period - period / 2


def _rot_error(r_goal: np.ndarray, r: np.ndarray) -> np.ndarray:
    """World-frame axis-angle taking r to r_goal (robosuite's OSC rotation delta is world-frame)."""
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, (r_goal @ r.T).flatten())
    v = np.zeros(3)
    mujoco.mju_quat2Vel(v, q, 1.0)  # axis * angle, the angle wrapped to [-pi, pi]
    return v


def _down_rot(closing_yaw: float) -> np.ndarray:
    """Gripper pointing straight down with its finger-closing axis (site x) at `closing_yaw`."""
    x = np.array([math.cos(closing_yaw), math.sin(closing_yaw), 0.0])
    z = np.array([0.0, 0.0, -1.0])
    return np.stack([x, np.cross(z, x), z], axis=1)


class ScriptedExpert:
    """Solves TabletopEnv scenes from privileged state. Satisfies evaluation.policy_api.RolloutPolicy."""

    chunk_size = 1

    def __init__(self, env, pos_gain: float = 1.0, rot_gain: float = 1.0, aim_noise: float = 0.0, seed: int = 0,
                 miss: float = 0.0):
        if not aim_noise >= 0:
            raise ValueError(f"ScriptedExpert: aim_noise is a distance in metres >= 0, got {aim_noise}")
        if not miss >= 0:
            raise ValueError(f"ScriptedExpert: miss is a distance in metres >= 0, got {miss}")
        self.env = env
        self.pos_gain, self.rot_gain = pos_gain, rot_gain
        self.aim_noise, self.seed, self.miss = float(aim_noise), int(seed), float(miss)
        self.reset()

    def reset(self) -> None:
        self.phase = 0
        self.phase_steps = 0
        self.regrasps = 0  # times the expert reopened after a lift that left the target behind
        self._yaw: float | None = None
        # the approach's first hover point is off the target by this much (x, y), until reached
        rng = np.random.default_rng(self.seed)
        self._aim = rng.normal(0.0, self.aim_noise, 2) if self.aim_noise > 0 else np.zeros(2)
        # the planned miss' side of the closing axis (its own stream: aim_noise's draw stays as it was)
        self._miss_sign = 1.0 if np.random.default_rng([self.seed, 0x3155]).random() < 0.5 else -1.0
        self._rest_z: float | None = None  # the target's centre height when the close began

    @property
    def rehearsing_miss(self) -> bool:
        """True from the start until the planned miss' close is over (always false with miss=0)."""
        return self.miss > 0 and self.regrasps == 0 and PHASES[self.phase] in ("approach", "descend", "close")

    @property
    def phase_name(self) -> str:
        return PHASES[self.phase]

    def _grasp_yaw(self) -> float:
        """Finger-closing axis yaw for the target, turning the wrist as little as possible: for the
        mug, keep the axis at least MUG_CLEAR away from the handle (the fingers then pass beside it);
        for the cube, align with a face normal (at most 45 degrees); round shapes: any yaw."""
        env = self.env
        obj = env.scene.target_object
        cur = math.atan2(env.eef_rot[1, 0], env.eef_rot[0, 0])
        q = env.object_quat(env.scene.target)
        obj_yaw = 2.0 * math.atan2(q[3], q[0])  # objects stay upright: yaw from the z-quaternion
        if obj.shape == "mug":
            off = _wrap(cur - obj_yaw, math.pi)  # closing axis relative to the handle direction
            if abs(off) >= MUG_CLEAR:
                return cur
            return cur + (math.copysign(MUG_CLEAR, off if off != 0 else 1.0) - off)
        if obj.shape == "cube":
            return cur + _wrap(obj_yaw - cur, math.pi / 2)
        return cur

    def _left_behind(self, opos: np.ndarray, eef: np.ndarray, grasp_h: float) -> bool:
        """The hand has risen from the close but the target has not left the table: the grasp missed
        (or the object slipped out), and a re-grasp is still allowed."""
        return (self._rest_z is not None and opos[2] - self._rest_z < LIFTED
                and eef[2] > TABLE_TOP_Z + grasp_h + MISS_CHECK_RISE and self.regrasps < MAX_REGRASPS)

    def _advance(self) -> None:
        self.phase += 1  # never past "retreat" (act() does not advance from it)
        self.phase_steps = 0

    def act(self, obs=None) -> np.ndarray:
        env = self.env
        scene = env.scene
        if scene is None:
            raise RuntimeError("reset the env before asking the expert to act")
        obj = scene.target_object
        grasp_h = min(obj.height / 2, 0.035)  # height of the grip site above the object bottom
        eef = env.eef_pos
        opos = env.object_pos(scene.target)
        plate = env.plate_pos(scene.target_plate)
        plate_top = TABLE_TOP_Z + 2 * PLATE_HALF_THICKNESS
        if self._yaw is None:
            self._yaw = self._grasp_yaw()

        while True:
            name = PHASES[self.phase]
            if name in ("lift", "carry") and self._left_behind(opos, eef, grasp_h):
                self.phase, self.phase_steps = PHASES.index("reopen"), 0
                self.regrasps += 1
                continue
            grip = 1.0 if name in ("close", "lift", "carry", "lower") else 0.0
            if name == "approach":
                goal = np.array([opos[0] + self._aim[0], opos[1] + self._aim[1], HOVER_Z])
                done = np.linalg.norm(goal[:2] - eef[:2]) < 0.01 and abs(goal[2] - eef[2]) < 0.03
                if done and self._aim.any():  # at the off-target hover point: now correct to the target
                    self._aim = np.zeros(2)
                    continue
            elif name in ("descend", "close"):
                goal = np.array([opos[0], opos[1], TABLE_TOP_Z + grasp_h])
                if self.rehearsing_miss:  # beside the target, across the finger-closing axis
                    goal[:2] += self.miss * self._miss_sign * np.array([-math.sin(self._yaw), math.cos(self._yaw)])
                if name == "descend":
                    done = np.linalg.norm(goal - eef) < 0.008
                else:
                    if self.phase_steps == 0:
                        self._rest_z = float(opos[2])
                    done = self.phase_steps >= BUDGET["close"]
            elif name == "lift":
                goal = np.array([eef[0], eef[1], CARRY_Z])
                done = abs(goal[2] - eef[2]) < 0.02
            elif name == "carry":  # bring the object's centre (not the hand) over the plate: the grip may have slipped
                goal = np.array([plate[0] + eef[0] - opos[0], plate[1] + eef[1] - opos[1], CARRY_Z])
                done = np.linalg.norm(goal[:2] - eef[:2]) < 0.012
            elif name == "lower":
                goal = np.array([plate[0] + eef[0] - opos[0], plate[1] + eef[1] - opos[1], plate_top + grasp_h + 0.012])
                done = np.linalg.norm(goal - eef) < 0.01
            elif name == "release":
                goal = eef.copy()
                done = self.phase_steps >= BUDGET["release"]
            elif name == "reopen":  # open and rise clear of the objects, then approach again
                goal = np.array([eef[0], eef[1], HOVER_Z])
                if abs(goal[2] - eef[2]) < 0.03 or self.phase_steps >= BUDGET["reopen"]:
                    self.phase, self.phase_steps = 0, 0
                    self._yaw = self._grasp_yaw()  # the target may have turned
                    continue
                done = False
            else:  # retreat: the last phase
                goal = np.array([eef[0], eef[1], CARRY_Z])
                done = False
            budget = BUDGET[name] + (AIM_BUDGET if name == "approach" and self.aim_noise > 0 else 0)
            if (done or self.phase_steps >= budget) and name not in ("retreat", "reopen"):
                self._advance()
                continue
            break
        self.phase_steps += 1
        a = np.zeros(7, dtype=np.float32)
        vmax = CARRY_SPEED if name in ("carry", "lower") else 1.0
        a[:3] = np.clip(self.pos_gain * (goal - eef) / POS_UNIT, -vmax, vmax)
        a[3:6] = np.clip(self.rot_gain * _rot_error(_down_rot(self._yaw), env.eef_rot) / ROT_UNIT, -ROT_SPEED, ROT_SPEED)
        a[6] = grip
        return a

    def act_chunk(self, obs=None) -> np.ndarray:
        return self.act(obs)[None, :]
