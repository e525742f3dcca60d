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


def patch_targets(seg: np.ndarray, scene: dict, grid: int, min_fraction: float = 0.0625) -> tuple[np.ndarray, np.ndarray]:
    """Instance labels uint8 [H, W] of one camera + its scene dict -> (colour ids, kind ids), each
    int64 [grid * grid] in row-major patch order (the towers' order)."""
    patches = _patch_pixels(seg, grid)
    p2 = patches.shape[1]
    labels = [int(v) for v in np.unique(patches) if v != 0]
    colour = np.zeros(grid * grid, np.int64)
    kind = np.zeros(grid * grid, np.int64)
    if not labels:
        return colour, kind
    counts = np.stack([(patches == v).sum(1) for v in labels], 1)  # [P, n_labels]
    best = counts.argmax(1)
    keep = counts.max(1) >= max(1, math.ceil(min_fraction * p2))
    objects = scene["objects"]
    for j, v in enumerate(labels):
        sel = keep & (best == j)
        if v == SEG_GRIPPER:
            kind[sel] = _KIND_ID["gripper"]
        elif v >= SEG_PLATE:
            kind[sel] = _KIND_ID["plate"]
        elif v - 1 < len(objects):
            o = objects[v - 1]
            colour[sel], kind[sel] = _COLOUR_ID[o["colour"]], _KIND_ID[o["shape"]]
        else:
            raise ValueError(f"instance label {v} names object slot {v - 1}, but the scene has {len(objects)} objects")
    return colour, kind


def object_patch_weights(seg: np.ndarray, scene: dict, grid: int, max_objects: int = 8,
                         min_pixels: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Per object, the share of its visible pixels in each patch: (weights float32 [max_objects,
    grid * grid], shape ids int64 [max_objects] into SHAPES, -100 for absent or < min_pixels
    visible). `weights @ patch_features` pools an object's patches (the towers' shape probe)."""
    patches = _patch_pixels(seg, grid)
    objects = scene["objects"]
    if len(objects) > max_objects:
        raise ValueError(f"scene has {len(objects)} objects, more than max_objects={max_objects}")
    weights = np.zeros((max_objects, grid * grid), np.float32)
    labels = np.full(max_objects, -100, np.int64)
    for k, o in enumerate(objects):
        count = (patches == k + 1).sum(1).astype(np.float32)
        if count.sum() >= min_pixels:
            weights[k] = count / count.sum()
            labels[k] = SHAPES.index(o["shape"])
    return weights, labels
