"""The scripted expert: solves scenes, is deterministic, is a RolloutPolicy."""

import numpy as np
import pytest

from anchoralign.evaluation.policy_api import RolloutPolicy
from anchoralign.sim.tabletop import ScriptedExpert, TabletopConfig, TabletopEnv

pytestmark = pytest.mark.mujoco


@pytest.fixture(scope="module")
def env():
    e = TabletopEnv(TabletopConfig())
    yield e
    e.close()


def run_episode(env, seed, max_steps=150):
    ex = ScriptedExpert(env)
    obs = env.reset(seed)
    ex.reset()
    actions = []
    for _ in range(max_steps):
        a = ex.act(obs)
        actions.append(a)
        obs, success, done, _ = env.step(a)
        if done:
            break
    return success, np.array(actions)


@pytest.mark.parametrize("seed", [0, 1])
def test_expert_solves_train_scenes(env, seed):
    success, actions = run_episode(env, seed)
    assert success, f"seed {seed}: {env.scene.instruction} failed after {len(actions)} steps"
    assert len(actions) <= 150
    assert actions.dtype == np.float32 and actions.shape[1] == 7
    assert np.all(np.abs(actions[:, :6]) <= 1.0) and set(np.unique(actions[:, 6])) <= {0.0, 1.0}


def test_expert_is_bit_for_bit_reproducible(env):
    s1, a1 = run_episode(env, 4, max_steps=25)
    s2, a2 = run_episode(env, 4, max_steps=25)
    np.testing.assert_array_equal(a1, a2)


def test_expert_is_a_rollout_policy(env):
    ex = ScriptedExpert(env)
    assert isinstance(ex, RolloutPolicy) and ex.chunk_size == 1
    obs = env.reset(0)
    ex.reset()
    chunk = ex.act_chunk(obs)
    assert chunk.shape == (1, 7)


@pytest.mark.slow
def test_expert_success_rate_over_60_episodes(env):
    results = [run_episode(env, 1000 + s)[0] for s in range(60)]
    assert np.mean(results) >= 0.95


@pytest.mark.slow
def test_expert_solves_heldout_targets():
    e = TabletopEnv(TabletopConfig(split="heldout"))
    try:
        results = [run_episode(e, 2000 + s)[0] for s in range(20)]
    finally:
        e.close()
    assert np.mean(results) >= 0.9
