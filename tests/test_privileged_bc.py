"""The privileged-BC ceiling benchmark: demos with true positions, an MLP, the evaluation runner."""

import numpy as np
import pytest

from experiments.privileged_bc import (
    FEATURES, PrivilegedDemos, collect_privileged, factory_for, fit, scene_features,
)
from anchoralign.sim.tabletop import sample_scene

# A research probe (experiments/), not the product: its end-to-end runs are minutes on a CPU.
pytestmark = pytest.mark.slow


def test_chunks_repeat_the_last_action_within_each_episode():
    a = np.arange(5 * 7, dtype=np.float32).reshape(5, 7)
    d = PrivilegedDemos(np.zeros((5, 8)), np.zeros((5, len(FEATURES))), a, np.array([0, 0, 0, 1, 1]), 0.0)
    c = d.chunks(3)
    assert c.shape == (5, 3, 7)
    np.testing.assert_array_equal(c[1], a[[1, 2, 2]])  # episode 0 ends at frame 2
    np.testing.assert_array_equal(c[3], a[[3, 4, 4]])  # episode 1 never reaches into episode 0
    assert d.first(1).actions.shape == (3, 7)


def test_demos_use_the_default_collection_seeds_and_the_mlp_fits_them():
    d = collect_privileged(2, seed=0, progress=False)
    assert d.n_episodes == 2 and d.proprio.shape[1] == 8 and d.features.shape[1] == len(FEATURES)
    # episode 0 is collect_demos' first attempt (seed 0): its features are that scene's
    np.testing.assert_allclose(d.features[0], scene_features(sample_scene(0, split="train", n_objects=(3, 4), n_plates=1)))
    model, l1 = fit(d, chunk_size=8, steps=300, seed=0)
    baseline = float(np.abs(d.chunks(8) - d.actions.mean(0)).mean())  # predicting the mean action
    assert l1 < 0.5 * baseline
    policy = factory_for(model)(type("Env", (), {"scene": sample_scene(0, split="train", n_objects=(3, 4), n_plates=1)})())
    obs = type("Obs", (), {"proprio": d.proprio[0]})()
    chunk = policy.act_chunk(obs)
    assert chunk.shape == (8, 7) and np.isfinite(chunk).all()


def test_perception_noise_is_one_offset_per_episode_of_the_given_size():
    """`--noise-cm`: the target's and the plate's x/y move by one draw per episode (RMS length = noise)."""
    from experiments.privileged_bc import PrivilegedMLP

    model = PrivilegedMLP(8 + len(FEATURES), 4)
    env = type("Env", (), {"scene": sample_scene(0, split="train", n_objects=(3, 4), n_plates=1)})()
    policy = factory_for(model, noise_cm=2.0)(env)
    offsets = []
    for _ in range(400):
        policy.reset()
        offsets.append(policy.offset.copy())
    o = np.stack(offsets)
    assert np.all(o[:, [2]] == 0)  # the height is not perturbed
    rms_cm = np.sqrt((o[:, :2] ** 2).sum(1).mean()) * 100
    assert 1.8 < rms_cm < 2.2, rms_cm
    assert np.all(factory_for(model)(env).offset == 0)


def test_relative_inputs_add_the_target_and_plate_minus_the_gripper():
    """`--relative`: the MLP also reads the target's and the plate's x/y minus the gripper's, in fit and in
    the rollout policy the factory builds."""
    from experiments.privileged_bc import PrivilegedMLP, mlp_inputs

    proprio = np.array([[0.1, -0.2, 1.0, 0, 0, 0, 0.04, 0.04]], np.float32)
    feats = np.array([[0.3, 0.1, 0.05, -0.1, 0.2]], np.float32)
    x = mlp_inputs(proprio, feats, relative=True)
    np.testing.assert_allclose(x[0, 13:], [0.2, 0.3, -0.2, 0.4], atol=1e-6)
    assert mlp_inputs(proprio, feats).shape == (1, 13)
    d = PrivilegedDemos(np.repeat(proprio, 4, 0), np.repeat(feats, 4, 0), np.zeros((4, 7), np.float32),
                        np.array([0, 0, 1, 1]), 0.0)
    model, _ = fit(d, chunk_size=2, steps=2, relative=True)
    assert model.mean.numel() == 17 and model.relative
    env = type("Env", (), {"scene": sample_scene(0, split="train", n_objects=(3, 4), n_plates=1)})()
    policy = factory_for(model)(env)
    assert policy.model.relative and policy.act_chunk(type("Obs", (), {"proprio": proprio[0]})()).shape == (2, 7)
    assert not factory_for(PrivilegedMLP(13, 2))(env).model.relative
