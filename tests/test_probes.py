"""Ridge probes: R² ≈ 1 on a linear target, ≈ 0 on shuffled targets; the classifier probe."""

import numpy as np
import pytest

from anchoralign.analysis.probes import (
    classifier_probe, discretize_actions, fit_ridge, group_split, instruction_split, pooled_r2, regression_probe)


def _data(n_ep=30, per_ep=20, d=16, seed=0):
    rng = np.random.default_rng(seed)
    groups = np.repeat(np.arange(n_ep), per_ep)
    f = rng.normal(size=(n_ep * per_ep, d))
    return f, groups, rng


def test_discretisation_bins():
    a = np.array([[-1.0, -0.999, 0.0, 0.999, 1.0, 2.0, 0.0], [0, 0, 0, 0, 0, 0, 1.0]])
    b = discretize_actions(a)
    assert b[0, :6].tolist() == [0, 0, 128, 255, 255, 255]
    assert b[0, 6] == 0 and b[1, 6] == 255  # gripper [0, 1] mapped onto [-1, 1]
    with pytest.raises(ValueError, match=r"\[n, 7\]"):
        discretize_actions(np.zeros((3, 6)))


def test_linear_target_r2_near_one():
    f, groups, rng = _data()
    y = f @ rng.normal(size=(16, 7)) + 0.01 * rng.normal(size=(len(f), 7))
    res = regression_probe(f, y, groups, seed=0)
    assert res.r2_test > 0.99


def test_shuffled_targets_r2_near_zero():
    f, groups, rng = _data()
    y = f @ rng.normal(size=(16, 7))
    y_shuffled = y[rng.permutation(len(y))]
    res = regression_probe(f, y_shuffled, groups, seed=0)
    assert abs(res.r2_test) < 0.1
    assert res.r2_test < 0.1 and res.lam >= 1.0  # validation picks strong shrinkage


def test_pooled_r2_is_pooled_over_dimensions():
    y = np.array([[0.0, 0.0], [2.0, 20.0]])
    pred = np.array([[1.0, 0.0], [1.0, 20.0]])
    # SSE = 2, SST = 2 + 200
    assert pooled_r2(y, pred) == pytest.approx(1 - 2 / 202)
    with pytest.raises(ValueError, match="constant"):
        pooled_r2(np.ones((3, 2)), np.ones((3, 2)))


def test_fit_ridge_zero_lambda_is_least_squares():
    f, _, rng = _data(n_ep=5, per_ep=20, d=4)
    y = f @ np.array([1.0, -2.0, 0.5, 3.0]) + 7.0
    m = fit_ridge(f, y, 0.0)
    assert np.allclose(m.predict(f)[:, 0], y)


def test_group_split_keeps_episodes_whole():
    groups = np.repeat(np.arange(10), 4)
    sp = group_split(groups, seed=3)
    sets = [set(groups[i]) for i in (sp.train, sp.val, sp.test)]
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    assert len(sp.train) + len(sp.val) + len(sp.test) == 40
    with pytest.raises(ValueError, match="at least 3 episodes"):
        group_split(np.zeros(5))


def test_direction_classifier_id_and_heldout():
    rng = np.random.default_rng(0)
    n_ep, per = 40, 15
    groups = np.repeat(np.arange(n_ep), per)
    instr = np.array([f"task {g % 8}" for g in groups])
    labels = rng.integers(0, 6, size=len(groups))
    centres = rng.normal(size=(6, 12)) * 3
    f = centres[labels] + rng.normal(size=(len(groups), 12))
    split, ood, held = instruction_split(instr, groups, seed=0)
    assert held and not set(instr[ood]) & set(instr[np.concatenate([split.train, split.val, split.test])])
    res = classifier_probe(f, labels, split, ood, held_out_instructions=held)
    assert res.acc_in_distribution > 0.9 and res.acc_held_out > 0.9
    # random labels: chance-level accuracy on held-out episodes
    res_rand = classifier_probe(f, rng.permutation(labels), split, ood)
    assert res_rand.acc_in_distribution < 0.35
