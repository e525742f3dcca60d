"""Per-patch colour/kind targets of the tiny VLM's dense vision loss."""

import numpy as np
import pytest

from anchoralign.data.vqa_patches import PATCH_COLOURS, PATCH_KINDS, patch_targets
from anchoralign.sim.tabletop.env import SEG_GRIPPER, SEG_PLATE

SCENE = {"objects": [{"colour": "red", "shape": "mug"}, {"colour": "pink", "shape": "ball"}]}


def test_majority_label_per_patch_with_a_coverage_floor():
    seg = np.zeros((16, 16), np.uint8)  # a 2x2 grid of 8x8 patches
    seg[0:5, 0:8] = 1  # patch 0: 40 px of the red mug ...
    seg[5:8, 0:8] = 2  # ... and 24 px of the pink ball: the mug wins
    seg[0:2, 8:10] = SEG_PLATE  # patch 1: 4 px of plate = 1/16 of the patch: kept
    seg[8:10, 0:1] = 2  # patch 2: 2 px of ball: below the floor -> none
    seg[8:16, 8:16] = SEG_GRIPPER  # patch 3: gripper
    colour, kind = patch_targets(seg, SCENE, grid=2)
    c, k = PATCH_COLOURS.index, PATCH_KINDS.index
    assert colour.tolist() == [c("red"), c("none"), c("none"), c("none")]
    assert kind.tolist() == [k("mug"), k("plate"), k("none"), k("gripper")]
    # a stricter floor drops the 4-pixel plate
    assert patch_targets(seg, SCENE, grid=2, min_fraction=0.1)[1].tolist() == [k("mug"), k("none"), k("none"), k("gripper")]


def test_patch_order_is_row_major():
    seg = np.zeros((16, 16), np.uint8)
    seg[0:8, 8:16] = 2  # top-right patch
    _, kind = patch_targets(seg, SCENE, grid=2)
    assert kind.tolist() == [0, PATCH_KINDS.index("ball"), 0, 0]


def test_bad_grid_and_unknown_object_are_named():
    with pytest.raises(ValueError, match="patch grid"):
        patch_targets(np.zeros((15, 15), np.uint8), SCENE, grid=2)
    seg = np.zeros((8, 8), np.uint8)
    seg[:] = 5
    with pytest.raises(ValueError, match="object slot 4, but the scene has 2 objects"):
        patch_targets(seg, SCENE, grid=1)


def test_object_patch_weights_pool_each_visible_object():
    from anchoralign.data.vqa_patches import object_patch_weights
    from anchoralign.sim.tabletop.vocabulary import COLOURS, SHAPES

    seg = np.zeros((16, 16), np.uint8)
    seg[0:4, 6:10] = 1  # the mug: 8 px in patch 0, 8 px in patch 1
    seg[15, 15] = 2  # the ball: one pixel, below min_pixels
    w, y, c = object_patch_weights(seg, SCENE, grid=2, max_objects=3)
    np.testing.assert_allclose(w[0], [0.5, 0.5, 0, 0])
    assert y.tolist() == [SHAPES.index("mug"), -100, -100] and not w[1:].any()
    assert c.tolist() == [COLOURS.index(SCENE["objects"][0]["colour"]), -100, -100]
    with pytest.raises(ValueError, match="max_objects=1"):
        object_patch_weights(seg, SCENE, grid=2, max_objects=1)
