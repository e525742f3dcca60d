"""LIBERO / LIBERO-PRO / LIBERO-Plus and CALVIN protocol logic against fakes; Meta-World for real."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from anchoralign.evaluation.benchmarks import BenchmarkError, load_benchmark
from anchoralign.evaluation.runner import RolloutConfig, evaluate, run_episode
from anchoralign.sim.calvin import protocol as CP
from anchoralign.sim.calvin.env import CalvinEvalEnv
from anchoralign.sim.libero import protocol as LP
from anchoralign.sim.libero.env import LiberoEvalEnv
from anchoralign.sim.perturbations import EpisodeSpec


# ---- LIBERO ----------------------------------------------------------------------------------------
class FakeLiberoSim:
    def __init__(self, suite, task, size):
        self.suite, self.task, self.size = suite, task, size
        self.actions, self.seeded, self.state = [], None, None
        self.success_after = 5  # policy steps

    def seed(self, s):
        self.seeded = s

    def reset(self):
        self.actions.clear()

    def _obs(self):
        img = np.zeros((self.size, self.size, 3), np.uint8)
        img[0, 0] = 255  # top-left marker: after the 180° flip it is bottom-right
        return {"agentview_image": img, "robot0_eye_in_hand_image": img.copy(), "robot0_eef_pos": np.ones(3),
                "robot0_eef_quat": np.array([0, 0, 0, 1.0]), "robot0_gripper_qpos": np.array([0.04, -0.04])}

    def set_init_state(self, s):
        self.state = s
        return self._obs()

    def step(self, a):
        self.actions.append(np.asarray(a).copy())
        policy_steps = len(self.actions) - LP.NUM_WAIT_STEPS
        return self._obs(), 0.0, policy_steps >= self.success_after, {}

    def close(self):
        pass


class FakeLiberoBackend:
    def __init__(self):
        self.sims = {}

    def n_tasks(self, suite):
        return 10

    def language(self, suite, task):
        return f"task {task} of {suite}"

    def init_states(self, suite, task):
        return [f"state{k}" for k in range(50)]

    def make_env(self, suite, task, size):
        self.sims[(suite, task)] = FakeLiberoSim(suite, task, size)
        return self.sims[(suite, task)]

    def classification(self):
        return [
            {"id": 1, "name": "t_view_30_0_100_0_0", "category": "Camera", "difficulty_level": 2, "suite": "libero_goal"},
            {"id": 2, "name": "t_view_60_0_100_0_0", "category": "Camera", "difficulty_level": 5, "suite": "libero_goal"},
            {"id": 3, "name": "t_light_3", "category": "Light", "difficulty_level": None, "suite": "libero_goal"},
        ]


class Walker:
    chunk_size = 1

    def reset(self):
        pass

    def act_chunk(self, obs):
        return np.array([[0.1, 0, 0, 0, 0, 0, 1.0]])


def test_libero_loop_wait_steps_flip_horizon_and_actions():
    be = FakeLiberoBackend()
    env = LiberoEvalEnv("libero", image_size=64, backend=be)
    obs = env.reset_episode(EpisodeSpec("libero_spatial", "clean", 0, 23, 0))
    sim = be.sims[("libero_spatial", 3)]  # episode 23 -> task 3, init state 2
    assert sim.state == "state2" and sim.seeded == 7 and env.max_steps == 220
    assert len(sim.actions) == LP.NUM_WAIT_STEPS and all(np.array_equal(a, LP.NOOP_ACTION) for a in sim.actions)
    assert obs.images["front"].shape == (64, 64, 3) and obs.images["front"][-1, -1].max() > 0
    assert obs.images["front"][0, 0].max() == 0 and obs.proprio.shape == (8,)
    out = run_episode(env, Walker(), EpisodeSpec("libero_spatial", "clean", 0, 23, 0), RolloutConfig())
    assert out.record.success and out.record.steps == 5
    assert sim.actions[-1][6] == 1.0 and len(sim.actions) == LP.NUM_WAIT_STEPS + 5  # gripper 1 = close
    assert LP.to_libero_action(np.array([0, 0, 0, 0, 0, 0, 0.0]))[6] == -1.0
    assert [LP.max_steps(s) for s in ("libero_object", "libero_goal_lan", "libero_10")] == [280, 300, 520]


def test_libero_pro_and_plus_cells():
    be = FakeLiberoBackend()
    pro = LiberoEvalEnv("libero_pro", image_size=32, backend=be)
    pro.reset_episode(EpisodeSpec("libero_goal", "position_swap", 1, 0, 0))
    assert ("libero_goal_swap", 0) in be.sims and pro.max_steps == 300
    plus = LiberoEvalEnv("libero_plus", image_size=32, backend=be)
    plus.reset_episode(EpisodeSpec("libero_goal", "camera", 5, 0, 0))
    assert be.sims[("libero_goal", "t_view_60_0_100_0_0")].state == "state0"  # one episode, init 0
    with pytest.raises(IndexError, match="only 1 variants"):
        plus.reset_episode(EpisodeSpec("libero_goal", "camera", 5, 1, 0))
    with pytest.raises(ValueError, match="no lighting variants"):
        plus.reset_episode(EpisodeSpec("libero_goal", "lighting", 1, 0, 0))
    with pytest.raises(ValueError, match="LIBERO-PRO has no axis"):
        LP.pro_suite("libero_goal", "camera")
    assert LP.episode_slot(49, 10) == (9, 4) and LP.episode_slot(0, 10) == (0, 0)
    with pytest.raises(ValueError):
        LP.episode_slot(500, 10)


@pytest.mark.parametrize("name", ["libero", "libero_pro", "libero_plus", "calvin"])
def test_missing_simulators_fail_at_once_with_install_hint(name):
    bench = load_benchmark(name, episodes=1)
    if all(importlib.util.find_spec(m.split(".")[0]) for m in bench.requires):
        pytest.skip(f"{name}'s packages are installed here")
    with pytest.raises(BenchmarkError, match="Install it: .*(git clone|pip)"):
        evaluate("expert", bench, progress=False)


# ---- CALVIN ----------------------------------------------------------------------------------------
class FakeCalvin:
    """A subtask completes after `need[k]` steps of dx > 0; subtask 'never' cannot complete."""

    def __init__(self, chains):
        self.chains, self.t, self.resets, self.steps = chains, 0, 0, 0

    def sequences(self, n):
        return self.chains[:n]

    def reset(self, state):
        self.resets += 1
        self.progress = 0
        return self._obs()

    def _obs(self):
        return {"rgb_obs": {"rgb_static": np.zeros((8, 8, 3), np.uint8), "rgb_gripper": np.zeros((4, 4, 3), np.uint8)},
                "robot_obs": np.zeros(15)}

    def step(self, a):
        self.steps += 1
        self.progress += 1
        self.last = a
        return self._obs()

    def info(self):
        return self.progress

    def completed(self, start, info, subtask):
        return subtask != "never" and info - start >= 3

    def annotation(self, subtask):
        return f"do {subtask}"


class CountingWalker(Walker):
    def __init__(self):
        self.resets = 0

    def reset(self):
        self.resets += 1


def test_calvin_chain_protocol():
    chains = [("s0", ("a", "b", "c", "d", "e")), ("s1", ("a", "b", "never", "d", "e"))]
    be = FakeCalvin(chains)
    env = CalvinEvalEnv(backend=be, num_sequences=2, ep_len=10)
    pol = CountingWalker()
    full = run_episode(env, pol, EpisodeSpec("D", "clean", 0, 0, 0), RolloutConfig())
    assert full.record.success and full.record.params["completed"] == 5 and full.record.steps == 15
    assert pol.resets == 5 and be.resets == 1  # policy reset per subtask, env never reset inside a chain
    assert be.last[6] == -1.0  # gripper closed -> CALVIN's -1
    part = run_episode(env, pol, EpisodeSpec("D", "clean", 0, 1, 0), RolloutConfig())
    assert not part.record.success and part.record.params["completed"] == 2 and part.record.steps == 3 + 3 + 10
    m = CP.chain_metrics([5, 2, 0, 3])
    assert m["sr@1"] == 0.75 and m["sr@3"] == 0.5 and m["sr@5"] == 0.25 and m["avg_len"] == 2.5


# ---- Meta-World (installed here) -----------------------------------------------------------------
@pytest.mark.mujoco
@pytest.mark.rollout
def test_metaworld_actions_and_expert():
    from anchoralign.sim.metaworld.env import from_metaworld, make_metaworld_env, to_metaworld

    a = np.array([0.3, -0.2, 0.1, 0.5, 0.5, 0.5, 1.0])
    back = from_metaworld(to_metaworld(a))
    assert np.allclose(back[[0, 1, 2, 6]], a[[0, 1, 2, 6]]) and np.allclose(to_metaworld(a), [0.2, 0.3, 0.1, 1.0])
    env = make_metaworld_env(tasks=["reach-v3"], max_steps=120, image_size=32)
    try:
        out = run_episode(env, env.make_expert(), EpisodeSpec("reach-v3", "clean", 0, 0, 0), RolloutConfig())
        assert out.record.success and out.record.steps < 120
        clean = env.reset_episode(EpisodeSpec("reach-v3", "clean", 0, 1, 0))
        clean_state = env.raw_obs.copy()
        for axis in ("camera", "lighting", "background", "sensor_noise", "robot_init", "layout", "language_rephrase"):
            o = env.reset_episode(EpisodeSpec("reach-v3", axis, 5, 1, 0))
            changed = (np.abs(o.images["front"].astype(int) - clean.images["front"]).mean() > 0.5
                       or o.instruction != clean.instruction
                       or np.abs(env.raw_obs[:7] - clean_state[:7]).max() > 0.01)  # hand or object moved
            assert changed and env.params, f"metaworld {axis} level 5 changed nothing"
            o0 = env.reset_episode(EpisodeSpec("reach-v3", axis, 0, 1, 0))
            assert np.array_equal(o0.images["front"], clean.images["front"]) and o0.instruction == clean.instruction
    finally:
        env.close()
