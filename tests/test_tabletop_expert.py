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


def test_aim_noise_hovers_off_target_then_corrects_and_still_succeeds(env):
    """aim_noise: the first hover point is off the target by the seed's offset; the expert reaches it,
    moves to above the true target, descends there and solves the scene. Same seed, same offset."""
    seed, noise = 5, 0.03  # collection passes the episode's seed; this one draws a 4.6 cm offset
    ex = ScriptedExpert(env, aim_noise=noise, seed=seed)
    offset = ex._aim.copy()
    assert np.linalg.norm(offset) == pytest.approx(0.0464, abs=1e-3)
    np.testing.assert_array_equal(ScriptedExpert(env, aim_noise=noise, seed=seed)._aim, offset)
    assert not np.array_equal(ScriptedExpert(env, aim_noise=noise, seed=seed + 1)._aim, offset)
    obs = env.reset(0)
    target = env.object_pos(env.scene.target)[:2].copy()
    closest_off, corrected_at, success = np.inf, None, False
    for t in range(150):
        a = ex.act(obs)
        if ex.phase_name == "approach" and corrected_at is None:
            closest_off = min(closest_off, float(np.linalg.norm(env.eef_pos[:2] - (target + offset))))
            if not ex._aim.any():
                corrected_at = t
        if ex.phase_name == "descend":
            break
        obs, success, done, _ = env.step(a)
    assert corrected_at is not None and closest_off < 0.012, (corrected_at, closest_off)
    assert np.linalg.norm(env.eef_pos[:2] - target) < 0.012  # it descends above the true target
    for _ in range(150 - t):
        obs, success, done, _ = env.step(ex.act(obs))
        if done:
            break
    assert success, env.scene.instruction
    with pytest.raises(ValueError, match="aim_noise"):
        ScriptedExpert(env, aim_noise=-0.01)


def test_a_planned_miss_closes_beside_the_target_then_the_expert_reopens_and_succeeds(env):
    """miss: the first close is made `miss` beside the target across the finger-closing axis and leaves
    the target on the table; the lift notices, the expert opens, rises, goes back and solves the scene on
    its second grasp. Without miss the same scene is solved at the first grasp."""
    obs = env.reset(0)
    ex = ScriptedExpert(env, seed=0, miss=0.035)
    target = env.object_pos(env.scene.target).copy()
    phases, closed_at, success = [], None, False
    for _ in range(150):
        a = ex.act(obs)
        phases.append(ex.phase_name)
        if ex.phase_name == "close" and closed_at is None:
            closed_at = env.eef_pos[:2].copy()
        if ex.phase_name == "lift":
            assert not ex.rehearsing_miss
        obs, success, done, _ = env.step(a)
        if done:
            break
    assert success and ex.regrasps == 1, (success, ex.regrasps)
    # the close was made ~3.5 cm beside the target (the controller is within ~1 cm of its goal by then)
    assert 0.025 < np.linalg.norm(closed_at - target[:2]) < 0.045
    reopen = phases.index("reopen")
    assert phases[reopen - 1] == "lift" and "approach" in phases[reopen:]
    assert phases.count("close") >= 2 * 8  # two closes of the full budget
    # a clean expert on the same scene never reopens
    obs = env.reset(0)
    clean = ScriptedExpert(env, seed=0)
    for _ in range(150):
        obs, success, done, _ = env.step(clean.act(obs))
        assert clean.phase_name != "reopen" and not clean.rehearsing_miss
        if done:
            break
    assert success and clean.regrasps == 0
    with pytest.raises(ValueError, match="miss is a distance"):
        ScriptedExpert(env, miss=-0.01)


def test_an_episode_does_not_depend_on_the_episodes_the_env_ran_before():
    """Demos are collected by several processes, each running the episodes it is handed in turn: an
    episode must come out bit-identical whatever ran before it in that env. (A parked slot kept the last
    scene's object mass, which entered the model statistics that scale the solver's tolerance: episode
    38's expert actions moved by up to 8e-6 after episode 0 or 5.)"""
    from anchoralign.data.collect import run_expert_episode

    cfg = TabletopConfig(image_size=32, max_steps=150)
    first, after = TabletopEnv(cfg), TabletopEnv(cfg)
    try:
        ref = run_expert_episode(first, 38, keep_images=False)
        for prev in (0, 5):
            run_expert_episode(after, prev, keep_images=False)
            again = run_expert_episode(after, 38, keep_images=False)
            assert np.array_equal(again.actions, ref.actions) and np.array_equal(again.states, ref.states), prev
    finally:
        first.close(), after.close()
