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


def test_question_referents_name_things_in_order_of_mention():
    from anchoralign.data.vqa_patches import question_referents
    from anchoralign.sim.tabletop.scene import TABLE_TOP_Z, VQA_REGION
    from anchoralign.sim.tabletop.vocabulary import instruction_for
    from anchoralign.sim.tabletop.vqa import T_TASK_DIRECTION

    (x0, x1), (y0, y1) = VQA_REGION
    scene = {"objects": [{"colour": "red", "shape": "mug", "xy": [x1, y0]},  # front, right corner: (1, -1)
                         {"colour": "blue", "shape": "cube", "xy": [(x0 + x1) / 2, (y0 + y1) / 2], "scale": 1.0},
                         {"colour": "blue", "shape": "can", "xy": [x0, y1]}],
             "plates": [{"xy": [x0, y0]}], "eef_pos": [x1, y1, TABLE_TOP_Z + 0.2]}
    pts, mask = question_referents("is the red mug left of the plate ?", "relation", scene)
    assert mask.tolist() == [True, True]
    np.testing.assert_allclose(pts[0, :2], [1, -1], atol=1e-6)
    np.testing.assert_allclose(pts[1], [-1, -1, 0], atol=1e-6)  # the plate: its centre at the table top
    assert pts[0, 2] > 0  # the mug's centre is above the table
    pts, mask = question_referents("which way should the gripper move to reach the blue cube ?", "gripper", scene)
    np.testing.assert_allclose(pts[0], [1, 1, 2.0], atol=1e-6)  # gripper first: 20 cm up = 2 (units of 10 cm)
    np.testing.assert_allclose(pts[1, :2], [0, 0], atol=1e-6)
    pts, mask = question_referents("what colour is the can ?", "colour", scene)  # a bare shape names its object
    assert mask.tolist() == [True, False]
    np.testing.assert_allclose(pts[0, :2], [-1, 1], atol=1e-6)
    task = T_TASK_DIRECTION[0].format(task=instruction_for("red", "mug"))  # names the plate: it is not a referent
    pts, mask = question_referents(task, "task_direction", scene)
    assert mask.tolist() == [True, True]
    np.testing.assert_allclose(pts[0, :2], [1, -1], atol=1e-6)
    np.testing.assert_allclose(pts[1], [1, 1, 2.0], atol=1e-6)
    assert not question_referents("what shape is the blue object ?", "shape", scene)[1].any()  # two blue things
    assert not question_referents("is there a red mug ?", "exist", scene)[1].any()  # not about one thing
    assert not question_referents("how many mugs are there ?", "count", scene)[1].any()
    no_eef = {k: v for k, v in scene.items() if k != "eef_pos"}
    assert question_referents("which way is the gripper from the red mug ?", "gripper", no_eef)[1].tolist() == [False, True]
