"""Scene specification: everything that varies between episodes, as plain frozen data.

Perturbation wrappers edit a `SceneSpec` (swap objects or positions, add distractors, make a
held-out attribute the target) and hand it to `TabletopEnv.reset(seed, scene=...)`. Coordinates
are world metres; the table centre is the origin of x/y, +x points away from the robot base,
+y to the robot's left.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .vocabulary import (
    COLOURS,
    HELDOUT_COLOURS,
    HELDOUT_SHAPES,
    PLATE_COLOURS,
    SHAPES,
    TRAIN_COLOURS,
    TRAIN_SHAPES,
    instruction_for,
)

TABLE_TOP_Z = 0.8  # robosuite TableArena surface height with table_offset (0, 0, 0.8)
PLATE_RADIUS = 0.07
PLATE_HALF_THICKNESS = 0.005


@dataclass(frozen=True)
class ShapeGeometry:
    """Size of a shape at scale 1: footprint radius (xy, handle included) and height."""

    footprint: float
    height: float
    grasp_symmetry: float  # the gripper yaw only matters modulo this angle (rad); 0 = any yaw


SHAPE_GEOMETRY: dict[str, ShapeGeometry] = {
    "mug": ShapeGeometry(footprint=0.045, height=0.06, grasp_symmetry=math.pi),
    "cube": ShapeGeometry(footprint=0.032, height=0.044, grasp_symmetry=math.pi / 2),
    "bowl": ShapeGeometry(footprint=0.031, height=0.032, grasp_symmetry=0.0),
    "can": ShapeGeometry(footprint=0.022, height=0.08, grasp_symmetry=0.0),
    "ball": ShapeGeometry(footprint=0.024, height=0.048, grasp_symmetry=0.0),
}

# Where objects and plates may be placed (world x/y, metres); reachable from the Panda base at x=-0.56.
ACTION_REGION = ((-0.16, 0.12), (-0.22, 0.22))
VQA_REGION = ((-0.20, 0.14), (-0.28, 0.28))
SCALE_RANGE = (0.9, 1.1)


@dataclass(frozen=True)
class ObjectSpec:
    colour: str
    shape: str
    xy: tuple[float, float]
    yaw: float = 0.0  # rad about +z; for the mug, the handle points along (cos yaw, sin yaw)
    scale: float = 1.0

    def __post_init__(self):
        if self.colour not in COLOURS:
            raise ValueError(f"unknown colour {self.colour!r}; use one of {COLOURS}")
        if self.shape not in SHAPES:
            raise ValueError(f"unknown shape {self.shape!r}; use one of {SHAPES}")
        if not 0.5 <= self.scale <= 1.5:
            raise ValueError(f"object scale {self.scale} outside [0.5, 1.5]")

    @property
    def name(self) -> str:
        return f"{self.colour} {self.shape}"

    @property
    def footprint(self) -> float:
        return SHAPE_GEOMETRY[self.shape].footprint * self.scale

    @property
    def height(self) -> float:
        return SHAPE_GEOMETRY[self.shape].height * self.scale


@dataclass(frozen=True)
class PlateSpec:
    xy: tuple[float, float]
    colour: str = "grey"

    def __post_init__(self):
        if self.colour not in PLATE_COLOURS:
            raise ValueError(f"unknown plate colour {self.colour!r}; use one of {PLATE_COLOURS}")


@dataclass(frozen=True)
class SceneSpec:
    objects: tuple[ObjectSpec, ...]
    plates: tuple[PlateSpec, ...]
    target: int = 0  # index into objects
    target_plate: int = 0  # index into plates
    split: str = "train"
    robot_noise: tuple[float, ...] = field(default=())  # joint offsets (rad) added to the Panda's init pose

    def __post_init__(self):
        if not self.objects:
            raise ValueError("a scene needs at least one object")
        if not self.plates:
            raise ValueError("a scene needs at least one plate")
        if not 0 <= self.target < len(self.objects):
            raise ValueError(f"target index {self.target} out of range for {len(self.objects)} objects")
        if not 0 <= self.target_plate < len(self.plates):
            raise ValueError(f"target_plate {self.target_plate} out of range for {len(self.plates)} plates")

    @property
    def target_object(self) -> ObjectSpec:
        return self.objects[self.target]

    @property
    def instruction(self) -> str:
        t = self.target_object
        plate = self.plates[self.target_plate].colour if len(self.plates) > 1 else None
        return instruction_for(t.colour, t.shape, plate)

    def replace(self, **kw) -> "SceneSpec":
        return replace(self, **kw)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "SceneSpec":
        return SceneSpec(
            objects=tuple(ObjectSpec(**{**o, "xy": tuple(o["xy"])}) for o in d["objects"]),
            plates=tuple(PlateSpec(**{**p, "xy": tuple(p["xy"])}) for p in d["plates"]),
            target=int(d["target"]),
            target_plate=int(d.get("target_plate", 0)),
            split=d.get("split", "train"),
            robot_noise=tuple(d.get("robot_noise", ())),
        )


def as_rng(rng_or_seed) -> np.random.Generator:
    if isinstance(rng_or_seed, np.random.Generator):
        return rng_or_seed
    return np.random.default_rng(rng_or_seed)


def place_footprints(rng, radii, region, clearance, tries=2000) -> list[tuple[float, float]] | None:
    """Rejection-sample centres so footprints stay `clearance` apart (room for the fingers)."""
    (x0, x1), (y0, y1) = region
    out: list[tuple[float, float]] = []
    for r in radii:
        for _ in range(tries):
            p = (float(rng.uniform(x0 + r, x1 - r)), float(rng.uniform(y0 + r, y1 - r)))
            if all(math.hypot(p[0] - q[0], p[1] - q[1]) >= r + rq + clearance for q, rq in zip(out, radii)):
                out.append(p)
                break
        else:
            return None
    return out


def sample_scene(
    rng_or_seed,
    split: str = "train",
    n_objects: tuple[int, int] | int = (3, 4),
    n_plates: int = 1,
    region=ACTION_REGION,
    clearance: float = 0.045,
    robot_noise: float = 0.02,
) -> SceneSpec:
    """Draw a scene. split="train": the target's colour and shape are both TRAIN_*;
    split="heldout": the target has a held-out colour or a held-out shape (or both).
    Distractors may use any attribute, but no other object shares the target's colour and shape.
    n_objects is an inclusive range (lo, hi) or an exact count.
    """
    if split not in ("train", "heldout"):
        raise ValueError(f"split must be 'train' or 'heldout', got {split!r}")
    lo, hi = (n_objects, n_objects) if isinstance(n_objects, int) else n_objects
    if not 1 <= lo <= hi:
        raise ValueError(f"n_objects must be a count >= 1 or a range lo <= hi, got {n_objects!r}")
    if not 1 <= n_plates <= len(PLATE_COLOURS):
        raise ValueError(f"n_plates must be in 1..{len(PLATE_COLOURS)}, got {n_plates}")
    rng = as_rng(rng_or_seed)
    for _ in range(100):
        n = int(rng.integers(lo, hi + 1))
        if split == "train":
            tc, ts = str(rng.choice(TRAIN_COLOURS)), str(rng.choice(TRAIN_SHAPES))
        else:
            mode = int(rng.integers(3))  # 0: held-out colour, 1: held-out shape, 2: both
            tc = str(rng.choice(HELDOUT_COLOURS if mode in (0, 2) else TRAIN_COLOURS))
            ts = str(rng.choice(HELDOUT_SHAPES if mode in (1, 2) else TRAIN_SHAPES))
        attrs = [(tc, ts)]
        while len(attrs) < n:
            a = (str(rng.choice(COLOURS)), str(rng.choice(SHAPES)))
            if a != (tc, ts):
                attrs.append(a)
        scales = [float(rng.uniform(*SCALE_RANGE)) for _ in attrs]
        radii = [PLATE_RADIUS] * n_plates + [SHAPE_GEOMETRY[s].footprint * k for (_, s), k in zip(attrs, scales)]
        xy = place_footprints(rng, radii, region, clearance)
        if xy is None:
            continue
        yaws = [float(rng.uniform(-math.pi, math.pi)) for _ in attrs]
        objs = [ObjectSpec(c, s, p, y, k) for (c, s), p, y, k in zip(attrs, xy[n_plates:], yaws, scales)]
        order = rng.permutation(n)  # the target is not always object 0
        objs = [objs[i] for i in order]
        target = int(np.argmax(order == 0))
        plate_cols = [str(c) for c in rng.choice(PLATE_COLOURS, size=n_plates, replace=False)] if n_plates > 1 else ["grey"]
        plates = tuple(PlateSpec(p, c) for p, c in zip(xy[:n_plates], plate_cols))
        noise = tuple(float(v) for v in rng.normal(0.0, robot_noise, size=7)) if robot_noise > 0 else ()
        return SceneSpec(tuple(objs), plates, target, int(rng.integers(n_plates)), split, noise)
    raise RuntimeError(
        f"could not place {hi} objects and {n_plates} plates in region {region} with clearance {clearance}; "
        "use fewer objects, a larger region or a smaller clearance"
    )
