"""The four diagnostic axes' label rules on hand-made episodes."""

import numpy as np
import pytest

from anchoralign.analysis.diagnostic_labels import (
    NO_LABEL, ORIENTATION_CLASSES, LabelRules, action_head_labels, completion_labels, direction_labels,
    dominant_direction, episode_labels, grasp_labels, orientation_labels, parse_answer, question)
from anchoralign.objectives.labels import DIRECTION_WORDS

R = LabelRules(translation_unit=1.0, rotation_unit=1.0)  # thresholds in raw units for hand-made data


def _ep(T, trans=None, rot=None, grip=None):
    a = np.zeros((T, 7))
    if trans is not None:
        a[:, :3] = trans
    if rot is not None:
        a[:, 3:6] = rot
    if grip is not None:
        a[:, 6] = grip
    return a


def test_dominant_axis_ties_and_signs():
    d = np.array([[1, 1, 1], [-1, 1, 0], [0, -2, 2], [0, 0, -0.5], [0, 0, 0], [0.1, -0.3, 0.2]])
    words = [DIRECTION_WORDS[i] if i >= 0 else None for i in dominant_direction(d)]
    assert words == ["forward", "backward", "right", "down", None, "right"]


def test_direction_magnitude_filter_and_consistency_window():
    T = 12
    trans = np.tile([0.0, 0.0, 0.01], (T, 1))  # up everywhere
    trans[2] = [0.0005, 0, 0]  # below mu = 0.001: dropped, and breaks consistency before it
    trans[9] = [0, 0.02, 0]  # a transient 'left'
    lab = direction_labels(_ep(T, trans), R)
    # frame t kept iff |d_t| >= mu, labels t..t+5 equal, t + 5 < T
    # frames 0,1 see frame 2 (forward) within 5; 3 sees 9? 3+5 = 8 -> kept; 4..8 see frame 9
    assert lab.frames.tolist() == [3]
    assert DIRECTION_WORDS[lab.labels[0]] == "up"
    # K = 0 disables the consistency filter, the magnitude filter stays
    lab0 = direction_labels(_ep(T, trans), LabelRules(consistency_k=0, translation_unit=1.0))
    assert 2 not in lab0.frames and len(lab0) == T - 1
    # the paper's mu applies after the unit conversion: 0.01 units * 0.05 m = 0.5 mm < 1 mm
    assert len(direction_labels(_ep(T, trans), LabelRules())) == 0


def test_task_completion_last_transition():
    g = np.array([0, 0, 1, 1, 1, 0, 0, 0.49, 0.5, 0.7])  # open, close at 2, open at 5, close at 8 (0.5 is closed)
    lab = completion_labels(_ep(10, grip=g), R)
    assert lab.labels.tolist() == [0] * 8 + [1, 1]
    none = completion_labels(_ep(10, grip=np.zeros(10)), R)
    assert len(none) == 0 and "no gripper transition" in none.excluded
    q = question("task_completion", "put the red cube on the plate.")
    assert q == ("In this current state do you think the robot has completed the task: "
                 "put the red cube on the plate? Answer in one word yes or no.")


def test_grasp_stages_are_seeded_and_cover_three_stages():
    T = 100
    g = np.zeros(T)
    g[30:70] = 1.0  # pick at 30, place at 70
    a = _ep(T, grip=g)
    lab1 = grasp_labels(a, R, episode_index=4)
    lab2 = grasp_labels(a, R, episode_index=4)
    lab3 = grasp_labels(a, R, episode_index=5)
    assert np.array_equal(lab1.frames, lab2.frames)
    assert not np.array_equal(lab1.frames, lab3.frames)
    f = lab1.frames
    assert len(f) == 30 and len(set(f.tolist())) == 30
    assert ((f < 30).sum(), ((f >= 30) & (f < 70)).sum(), (f >= 70).sum()) == (10, 10, 10)
    assert np.array_equal(lab1.labels, ((f >= 30) & (f < 70)).astype(int))
    # a short stage contributes all its frames
    g2 = np.zeros(20)
    g2[3:15] = 1
    assert len(grasp_labels(_ep(20, grip=g2), R)) == 3 + 10 + 5
    # no place event -> excluded
    g3 = np.zeros(20)
    g3[5:] = 1
    assert "pick-and-place" in grasp_labels(_ep(20, grip=g3), R).excluded


def test_orientation_gates_and_classes():
    W = 7
    deg = np.radians(1.0) / W  # per-frame rotation giving a 1-degree window
    rules = LabelRules(rotation_unit=1.0)
    cases = {
        # per-frame rotation (rad) -> expected class, or None if discarded by the noise gate
        (0.5 * deg, 0, 0): None,  # 0.5 deg < 0.57 deg
        (0.8 * deg, 0, 0): "no_rotation",  # between the gates
        (2 * deg, 0, 0): "roll_ccw",
        (-2 * deg, 0, 0): "roll_cw",
        (0, 2 * deg, 0): "pitch_down",
        (0, -2 * deg, 0): "pitch_up",
        (0, 0, 2 * deg): "yaw_left",
        (0, 0, -2 * deg): "yaw_right",
        (2 * deg, 2 * deg, -2 * deg): "roll_ccw",  # tie: roll > pitch > yaw
    }
    for rot, want in cases.items():
        lab = orientation_labels(_ep(10, rot=np.tile(rot, (10, 1))), rules)
        if want is None:
            assert len(lab) == 0, rot
        else:
            assert len(lab) == 10 - W + 1 and {ORIENTATION_CLASSES[c] for c in lab.labels} == {want}, rot
    # the window accumulates: a single rotated frame labels exactly the windows that contain it
    rot = np.zeros((20, 3))
    rot[10, 2] = np.radians(3)
    lab = orientation_labels(_ep(20, rot=rot), rules)
    assert lab.frames.tolist() == list(range(4, 11))
    # the default unit: 0.5 rad per action unit
    assert len(orientation_labels(_ep(10, rot=np.tile((0.8 * deg / 0.5, 0, 0), (10, 1))))) == 4


def test_action_head_on_ground_truth_chunks_matches_every_label():
    rng = np.random.default_rng(0)
    T, K = 120, 8
    a = np.zeros((T, 7))
    a[:, :3] = np.repeat(rng.normal(size=(12, 3)), 10, axis=0) + 0.3 * rng.normal(size=(T, 3))
    a[:, 3:6] = np.repeat(rng.normal(size=(12, 3)) * 0.05, 10, axis=0)
    a[:, 6] = (np.arange(T) >= 40) & (np.arange(T) < 90)
    pad = np.concatenate([a, np.repeat(a[-1:], K, 0)])
    chunks = np.stack([pad[t:t + K] for t in range(T)])
    head = action_head_labels(chunks)
    gt = episode_labels(a, LabelRules(), episode_index=0)
    for axis, lab in gt.items():
        assert len(lab) > 0, axis
        assert np.array_equal(head[axis][lab.frames], lab.labels), axis


def test_answer_parsing():
    assert parse_answer("direction", "The robot moves Left.") == 2
    assert parse_answer("direction", "backwards then up") == 1
    assert parse_answer("direction", "purple") == NO_LABEL
    assert parse_answer("task_completion", "Yes") == 1
    assert parse_answer("grasp", "it is closed") == 1
    assert parse_answer("orientation", "roll counter-clockwise") == 2
    assert parse_answer("orientation", "yaw_right") == 6
    assert parse_answer("orientation", "no rotation") == 0
    with pytest.raises(ValueError, match="unknown diagnostic axis"):
        parse_answer("speed", "fast")


def test_bad_rules_are_named():
    with pytest.raises(ValueError, match="gripper_theta"):
        LabelRules(gripper_theta=1.5)
    with pytest.raises(ValueError, match=r"\[T, 7\]"):
        direction_labels(np.zeros((5, 6)))
