"""Per-patch targets for the tiny VLM's dense vision loss, from the corpus's instance labels.

Each image patch gets the colour and the kind of thing (a shape, the plate, the gripper) that covers
most of its pixels, or "none" when no labelled thing covers at least `min_fraction` of it. The
next-token loss alone teaches the towers shape very slowly (a 5 px mug vs can; README, "The tiny VLM
and why it learns slowly"); these targets say directly what each patch shows, as a detector's
pretraining would.
"""

from __future__ import annotations

import math

import numpy as np

from anchoralign.sim.tabletop.env import SEG_GRIPPER, SEG_PLATE
from anchoralign.sim.tabletop.scene import SHAPE_GEOMETRY, TABLE_TOP_Z, VQA_REGION
from anchoralign.sim.tabletop.vocabulary import COLOURS, SHAPES

PATCH_COLOURS: tuple[str, ...] = ("none",) + COLOURS
PATCH_KINDS: tuple[str, ...] = ("none",) + SHAPES + ("plate", "gripper")
_COLOUR_ID = {c: i for i, c in enumerate(PATCH_COLOURS)}
_KIND_ID = {k: i for i, k in enumerate(PATCH_KINDS)}


def _patch_pixels(seg: np.ndarray, grid: int) -> np.ndarray:
    """Instance labels [H, H] -> [grid * grid, pixels per patch], patches row-major (the towers' order)."""
    if seg.ndim != 2 or seg.shape[0] != seg.shape[1] or seg.shape[0] % grid:
        raise ValueError(f"segmentation {seg.shape} does not split into a {grid}x{grid} patch grid; "
                         "the corpus image_size must be a multiple of the backbone's patch grid")
    p = seg.shape[0] // grid
    return seg.reshape(grid, p, grid, p).transpose(0, 2, 1, 3).reshape(grid * grid, p * p)


def _patch_owners(seg: np.ndarray, grid: int, min_fraction: float) -> np.ndarray:
    """The instance label covering most of each patch (0 when none covers min_fraction of it): int [grid^2]."""
    patches = _patch_pixels(seg, grid)
    labels = [int(v) for v in np.unique(patches) if v != 0]
    owner = np.zeros(grid * grid, np.int64)
    if labels:
        counts = np.stack([(patches == v).sum(1) for v in labels], 1)  # [P, n_labels]
        keep = counts.max(1) >= max(1, math.ceil(min_fraction * patches.shape[1]))
        owner[keep] = np.asarray(labels)[counts.argmax(1)[keep]]
    return owner


def _object_of(v: int, objects: list) -> dict:
    if v - 1 >= len(objects):
        raise ValueError(f"instance label {v} names object slot {v - 1}, but the scene has {len(objects)} objects")
    return objects[v - 1]


def patch_targets(seg: np.ndarray, scene: dict, grid: int, min_fraction: float = 0.0625) -> tuple[np.ndarray, np.ndarray]:
    """Instance labels uint8 [H, W] of one camera + its scene dict -> (colour ids, kind ids), each
    int64 [grid * grid] in row-major patch order (the towers' order)."""
    owner = _patch_owners(seg, grid, min_fraction)
    colour = np.zeros(grid * grid, np.int64)
    kind = np.zeros(grid * grid, np.int64)
    for v in np.unique(owner[owner > 0]).tolist():
        sel = owner == v
        if v == SEG_GRIPPER:
            kind[sel] = _KIND_ID["gripper"]
        elif v >= SEG_PLATE:
            kind[sel] = _KIND_ID["plate"]
        else:
            o = _object_of(v, scene["objects"])
            colour[sel], kind[sel] = _COLOUR_ID[o["colour"]], _KIND_ID[o["shape"]]
    return colour, kind


# Normalisation of the geometry targets: the VQA region's centre and half extent in x and y (metres),
# heights above the table top in units of 10 cm.
_REGION_CENTRE = np.array([(lo + hi) / 2 for lo, hi in VQA_REGION])
_REGION_HALF = np.array([(hi - lo) / 2 for lo, hi in VQA_REGION])
GEOMETRY_DIMS = ("x", "y", "z", "height")


def patch_geometry(seg: np.ndarray, scene: dict, grid: int, min_fraction: float = 0.0625) -> tuple[np.ndarray, np.ndarray]:
    """Where the thing each patch shows is, in the world: (float32 [grid^2, 4], bool mask [grid^2]).

    Columns (GEOMETRY_DIMS): the object's centre x, y in the robot's frame (normalised to the VQA
    region, so [-1, 1] inside it), its centre height and its height above the table (in 10 cm). The
    plate is its centre at the table top; the gripper is `scene["eef_pos"]` (corpus version >= 3),
    height 0. Patches that show nothing labelled (table, arm links, background) are masked out.
    These targets put the 3-D position into each token, so "is the red mug left of the can ?"
    compares two numbers the tokens carry instead of a perspective the LM must learn."""
    owner = _patch_owners(seg, grid, min_fraction)
    out = np.zeros((grid * grid, len(GEOMETRY_DIMS)), np.float32)
    objects, plates = scene["objects"], scene.get("plates", [])
    for v in np.unique(owner[owner > 0]).tolist():
        if v == SEG_GRIPPER:
            if "eef_pos" not in scene:
                raise ValueError("the scene has no eef_pos (VQA corpus version < 3): regenerate the corpus with "
                                 "`python collect.py kind=vqa overwrite=true`")
            (x, y, z), h = scene["eef_pos"], 0.0
        elif v >= SEG_PLATE:
            (x, y), z, h = plates[v - SEG_PLATE]["xy"], TABLE_TOP_Z, 0.0
        else:
            o = _object_of(v, objects)
            h = SHAPE_GEOMETRY[o["shape"]].height * float(o.get("scale", 1.0))
            (x, y), z = o["xy"], TABLE_TOP_Z + h / 2
        xy = (np.array([x, y]) - _REGION_CENTRE) / _REGION_HALF
        out[owner == v] = [xy[0], xy[1], (z - TABLE_TOP_Z) / 0.1, h / 0.1]
    return out, owner > 0


def object_patch_weights(seg: np.ndarray, scene: dict, grid: int, max_objects: int = 8,
                         min_pixels: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per object, the share of its visible pixels in each patch: (weights float32 [max_objects,
    grid * grid], shape ids int64 [max_objects] into SHAPES, colour ids int64 [max_objects] into
    COLOURS; ids -100 for absent or < min_pixels visible). `weights @ patch_features` pools an
    object's patches (the towers' object probe)."""
    patches = _patch_pixels(seg, grid)
    objects = scene["objects"]
    if len(objects) > max_objects:
        raise ValueError(f"scene has {len(objects)} objects, more than max_objects={max_objects}")
    weights = np.zeros((max_objects, grid * grid), np.float32)
    labels = np.full(max_objects, -100, np.int64)
    colours = np.full(max_objects, -100, np.int64)
    for k, o in enumerate(objects):
        count = (patches == k + 1).sum(1).astype(np.float32)
        if count.sum() >= min_pixels:
            weights[k] = count / count.sum()
            labels[k] = SHAPES.index(o["shape"])
            colours[k] = COLOURS.index(o["colour"])
    return weights, labels, colours


# The things a question is about, in the order it names them: up to REFERENT_SLOTS of them.
REFERENT_SLOTS = 2
REFERENT_DIMS = ("x", "y", "z")  # as patch_geometry's first three columns
_TASK_QTYPES = ("task_direction", "task_done")  # about fetching an object: the object, then the gripper


def _point(thing: str, scene: dict) -> np.ndarray | None:
    """patch_geometry's normalised (x, y, z) of "red mug", "plate" or "gripper" in `scene`; None when
    the name is absent or ambiguous (two red mugs)."""
    if thing == "gripper":
        if "eef_pos" not in scene:
            return None
        x, y, z = scene["eef_pos"]
    elif thing == "plate":
        plates = scene.get("plates", [])
        if len(plates) != 1:
            return None
        (x, y), z = plates[0]["xy"], TABLE_TOP_Z
    else:
        hits = [o for o in scene["objects"] if thing in (f"{o['colour']} {o['shape']}", o["shape"], o["colour"])]
        if len(hits) != 1:
            return None
        o = hits[0]
        (x, y), z = o["xy"], TABLE_TOP_Z + SHAPE_GEOMETRY[o["shape"]].height * float(o.get("scale", 1.0)) / 2
    xy = (np.array([x, y]) - _REGION_CENTRE) / _REGION_HALF
    return np.array([xy[0], xy[1], (z - TABLE_TOP_Z) / 0.1], np.float32)


def question_referents(question: str, qtype: str, scene: dict) -> tuple[np.ndarray, np.ndarray]:
    """Where the things a question names are: (float32 [REFERENT_SLOTS, 3], bool [REFERENT_SLOTS]).

    Slots follow the order of mention ("which way is the red mug from the plate ?": the mug, then the
    plate; "which way should the gripper move to reach the can ?": the gripper, then the can); the
    task templates name the object, and the gripper fills the second slot (their answers are about the
    gripper's next move). A bare shape or colour ("what colour is the mug ?") names the one object that
    has it. Questions about no single thing (count, exist, captions, word facts) get an empty mask, as
    does a name the scene holds twice. These are pretraining's referent targets: the LM's state at the
    answer learns where what the question is about is (`pretrain.referent_loss_weight`)."""
    out = np.zeros((REFERENT_SLOTS, len(REFERENT_DIMS)), np.float32)
    mask = np.zeros(REFERENT_SLOTS, bool)
    if qtype in ("count", "exist", "caption", "word"):
        return out, mask
    words = question.replace("?", " ").replace(".", " ").replace(":", " ").split()
    things: list[str] = []  # "red mug", "mug", "red", "plate", "gripper", in order of mention
    k = 0
    while k < len(words):
        w = words[k]
        if w in COLOURS and k + 1 < len(words) and words[k + 1] in SHAPES:
            things.append(f"{w} {words[k + 1]}")
            k += 2
            continue
        if w in SHAPES or w in COLOURS or w in ("plate", "gripper"):
            things.append(w)
        k += 1
    if qtype in _TASK_QTYPES:
        things = [t for t in things if t not in ("plate", "gripper")][:1] + ["gripper"]
    for slot, thing in enumerate(things[:REFERENT_SLOTS]):
        p = _point(thing, scene)
        if p is not None:
            out[slot], mask[slot] = p, True
    return out, mask
