"""collect.py: only successful episodes are written, the summary, the real world end to end."""

import json
from dataclasses import dataclass

import numpy as np
import pytest

import anchoralign.sim.tabletop as tabletop
from anchoralign.data.collect import EPISODE_SEED_STRIDE, SUMMARY_FILE, CollectConfigError, collect_demos
from anchoralign.data.lerobot import layout as L
from anchoralign.data.lerobot.check import check_dataset
from anchoralign.data.lerobot.reader import LeRobotSource


@dataclass
class _Obs:
    images: dict
    proprio: np.ndarray
    instruction: str = ""


@dataclass
class _Cfg:
    image_size: int = 16
    max_steps: int = 12
    split: str = "train"
    control_freq: int = 20
    cameras: tuple = ("front", "wrist")


class FakeEnv:
    """Episodes with an odd seed fail (time out); even seeds succeed after 5 + seed % 4 steps."""

    def __init__(self, cfg):
        self.cfg = _Cfg(image_size=cfg.image_size, max_steps=cfg.max_steps, split=cfg.split)
        self.closed = False

    def reset(self, seed):
        self.seed, self.t = seed, 0
        self.instruction = f"pick up the thing {seed % 2}"
        return self._obs()

    def _obs(self):
        s = self.cfg.image_size
        img = np.full((s, s, 3), (self.t * 20) % 256, np.uint8)
        return _Obs({"front": img, "wrist": 255 - img}, np.full(8, self.t, np.float32), self.instruction)

    def step(self, action):
        self.t += 1
        success = self.seed % 2 == 0 and self.t >= 5 + self.seed % 4
        done = success or self.t >= self.cfg.max_steps
        return self._obs(), success, done, {}

    def close(self):
        self.closed = True


class FakeExpert:
    rehearsing_miss = False  # ScriptedExpert's interface that run_expert_episode reads
    regrasps = 0

    def __init__(self, env, **kwargs):
        self.env = env

    def act(self, obs):
        return np.array([0.1, -0.2, 0.3, 0, 0, 0, float(self.env.t >= 3)], np.float32)


def test_only_successes_are_written(tmp_path, monkeypatch):
    monkeypatch.setattr(tabletop, "TabletopEnv", FakeEnv)
    monkeypatch.setattr(tabletop, "ScriptedExpert", FakeExpert)
    out = tmp_path / "demos"
    s = collect_demos(n_episodes=3, out=out, seed=0, image_size=16, max_steps=12, progress=False)
    # seeds 0..5: the odd ones fail, so 3 kept needs 5 tries (0, 2, 4 succeed)
    assert (s.episodes_tried, s.episodes_kept) == (5, 3)
    assert s.expert_success_rate == pytest.approx(0.6)
    assert s.kept_seeds == [0, 2, 4]
    lengths = [5, 7, 5]  # 5 + seed % 4
    assert s.frames == sum(lengths) and s.env_steps == sum(lengths) + 2 * 12
    saved = json.loads((out / SUMMARY_FILE).read_text())
    assert saved["episodes_kept"] == 3 and saved["episodes_tried"] == 5 and saved["wall_time_s"] > 0
    src = LeRobotSource(out)
    assert [src.episode_length(e) for e in range(3)] == lengths
    assert src.instruction(0) == "pick up the thing 0"
    # step t pairs the observation before the action with that action
    np.testing.assert_array_equal(src.states(1)[:, 0], np.arange(7))
    np.testing.assert_array_equal(src.actions(1)[:, 6], (np.arange(7) >= 3).astype(np.float32))
    assert check_dataset(out).ok


def test_seed_offsets_are_distinct(tmp_path, monkeypatch):
    monkeypatch.setattr(tabletop, "TabletopEnv", FakeEnv)
    monkeypatch.setattr(tabletop, "ScriptedExpert", FakeExpert)
    s = collect_demos(n_episodes=1, out=tmp_path / "d", seed=2, image_size=16, max_steps=12, progress=False)
    assert s.kept_seeds == [2 * EPISODE_SEED_STRIDE]


def test_gives_up_after_max_tries(tmp_path, monkeypatch):
    class NeverEnv(FakeEnv):
        def reset(self, seed):
            return super().reset(2 * seed + 1)  # always an odd (failing) seed

    monkeypatch.setattr(tabletop, "TabletopEnv", NeverEnv)
    monkeypatch.setattr(tabletop, "ScriptedExpert", FakeExpert)
    with pytest.raises(RuntimeError, match="failed all 4"):
        collect_demos(n_episodes=2, out=tmp_path / "d", max_tries=4, image_size=16, max_steps=6, progress=False)
    assert not (tmp_path / "d" / L.INFO_PATH).exists()
    assert not any(p.name.startswith(".d.tmp") for p in tmp_path.iterdir())


@pytest.mark.mujoco
def test_real_world_one_episode(tmp_path):
    """The real TabletopEnv + ScriptedExpert, one episode at 32 px."""
    out = tmp_path / "real"
    s = collect_demos(n_episodes=1, out=out, seed=0, image_size=32, progress=False)
    assert s.episodes_kept == 1 and s.episodes_tried >= 1
    rep = check_dataset(out)
    assert rep.ok, rep.problems
    info = json.loads((out / L.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0" and info["features"]["observation.images.front"]["shape"] == [32, 32, 3]
    src = LeRobotSource(out)
    assert src.episode_length(0) == s.frames <= 150
    assert "pick up" in src.instruction(0)
    g = src.actions(0)[:, 6]
    assert g.min() >= 0 and g.max() <= 1  # project gripper convention



@pytest.mark.mujoco
def test_metaworld_one_episode_through_collect_py(tmp_path):
    """`collect.py benchmark=metaworld`: the data floor drives Meta-World's scripted expert and writes LeRobot."""
    pytest.importorskip("metaworld")
    from anchoralign.data.collect import run_collect

    out = tmp_path / "mw"
    s = run_collect({"benchmark": {"name": "metaworld", "suites": ["reach-v3"]}, "n_episodes": 1, "out": str(out),
                     "image_size": 32, "max_steps": 150, "progress": False})
    assert s["kind"] == "metaworld" and s["episodes_kept"] == 1 and s["per_task_success"]["reach-v3"] > 0
    assert check_dataset(out).ok
    assert json.loads((out / SUMMARY_FILE).read_text())["episodes_kept"] == 1
    src = LeRobotSource(out)
    assert src.episode_length(0) == s["frames"] and src.actions(0).shape[1] == 7

def test_interrupted_collection_leaves_nothing_complete(tmp_path, monkeypatch):
    class InterruptedEnv(FakeEnv):
        def reset(self, seed):
            if seed >= 2:
                raise KeyboardInterrupt  # Ctrl-C during the third episode
            return super().reset(0)

    monkeypatch.setattr(tabletop, "TabletopEnv", InterruptedEnv)
    monkeypatch.setattr(tabletop, "ScriptedExpert", FakeExpert)
    with pytest.raises(KeyboardInterrupt):
        collect_demos(n_episodes=5, out=tmp_path / "d", image_size=16, max_steps=12, progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor its temp dir


def test_stale_temp_dir_of_a_killed_writer_is_removed(tmp_path):
    from anchoralign.testing.lerobot import write_synthetic_dataset

    stale = tmp_path / ".d.tmp-999999999-deadbeef"  # no such pid
    (stale / "meta").mkdir(parents=True)
    write_synthetic_dataset(tmp_path / "d", n_episodes=1, image_size=16)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d"]


@pytest.mark.mujoco
@pytest.mark.subprocess
@pytest.mark.slow
def test_worker_processes_collect_the_same_dataset(tmp_path):
    """workers=2 runs the expert in spawned processes; the kept episodes, their order and contents are
    those of the in-process collection (each episode depends on its seed only)."""
    # aim_noise reaches the workers' experts too (their demos equal the in-process ones, not the clean ones)
    # (and so does dart_noise)
    one = collect_demos(n_episodes=2, out=tmp_path / "one", seed=0, image_size=32, progress=False, aim_noise=0.03,
                        dart_noise=0.005)
    two = collect_demos(n_episodes=2, out=tmp_path / "two", seed=0, image_size=32, progress=False, workers=2,
                        aim_noise=0.03, dart_noise=0.005)
    clean = collect_demos(n_episodes=2, out=tmp_path / "clean", seed=0, image_size=32, progress=False)
    assert one.kept_seeds == two.kept_seeds and one.frames == two.frames
    summary = json.loads((tmp_path / "two" / SUMMARY_FILE).read_text())
    assert one.aim_noise == 0.03 and summary["aim_noise"] == 0.03 and summary["dart_noise"] == 0.005
    a, b, c = LeRobotSource(tmp_path / "one"), LeRobotSource(tmp_path / "two"), LeRobotSource(tmp_path / "clean")
    for e in range(2):
        assert a.instruction(e) == b.instruction(e)
        np.testing.assert_array_equal(a.actions(e), b.actions(e))
    assert not np.array_equal(a.actions(1), c.actions(1))  # episode 1's seed draws a 2.7 cm hover offset
    with pytest.raises(CollectConfigError, match="workers must be a positive integer"):
        collect_demos(n_episodes=1, out=tmp_path / "bad", workers=0)
    for bad in (-0.01, 0.5, "0.02"):
        with pytest.raises(CollectConfigError, match="aim_noise is the expert's hover offset"):
            collect_demos(n_episodes=1, out=tmp_path / "bad", aim_noise=bad)
    assert not (tmp_path / "bad").exists()


@pytest.mark.mujoco
def test_dart_executes_noise_on_the_way_to_the_grasp_and_labels_the_experts_correction():
    """dart_noise: the env steps with the expert's action plus correlated noise while the gripper goes to the
    grasp; the recorded actions are the expert's own at the states reached (which differ from the clean
    run's: the expert corrects); nothing is noised from the close on, nor rotation or gripper; the noise
    is drawn from the episode's seed."""
    from anchoralign.data.collect import run_expert_episode

    class Recording(tabletop.TabletopEnv):
        def reset(self, seed):
            self.executed = []
            return super().reset(seed)

        def step(self, action):
            self.executed.append(np.array(action, copy=True))
            return super().step(action)

    env = Recording(tabletop.TabletopConfig(image_size=16, max_steps=150))
    try:
        clean = run_expert_episode(env, 0, keep_images=False)
        assert clean.success and np.array_equal(np.stack(env.executed), clean.actions)  # no noise: labels ran
        noisy = run_expert_episode(env, 0, keep_images=False, dart_noise=0.01)
        diff = np.stack(env.executed) - noisy.actions
        close = int(np.argmax(noisy.actions[:, 6] > 0))  # the first step the expert closes the gripper
        assert noisy.success and 20 < close < len(noisy.actions)
        assert not diff[:, 3:].any() and not diff[close:].any()
        assert (np.abs(diff[:close, :3]).max(axis=1) > 0).mean() > 0.9  # clipping at the action bound aside
        # 1 cm of the controller's goal per step is 0.2 action units (POS_UNIT 5 cm); the AR(1) drift starts at 0
        assert 0.1 < diff[:close, :3].std() < 0.3
        assert len(noisy.actions) != len(clean.actions) or not np.array_equal(noisy.actions, clean.actions)
        assert not np.allclose(noisy.actions[:close, :3], clean.actions[:close, :3])
        again = run_expert_episode(env, 0, keep_images=False, dart_noise=0.01)
        assert np.array_equal(again.actions, noisy.actions) and np.array_equal(again.states, noisy.states)
    finally:
        env.close()
    for bad in (-0.01, 0.2, True):
        with pytest.raises(CollectConfigError, match="dart_noise is the std of DART's executed noise"):
            collect_demos(n_episodes=1, out="/nonexistent/never-made", dart_noise=bad)


@pytest.mark.mujoco
def test_regrasp_demos_start_after_the_planned_miss_and_show_the_retry():
    """regrasp_fraction: a chosen episode is recorded from the step after the planned miss' close: its first
    action lifts with the gripper closed, the expert then opens, goes back and closes again; the steps
    of the miss are not in it. The choice and the distance come from the episode's seed alone."""
    from anchoralign.data.collect import MISS_RANGE, planned_miss, run_expert_episode

    env = tabletop.TabletopEnv(tabletop.TabletopConfig(image_size=16, max_steps=150))
    try:
        clean = run_expert_episode(env, 0, keep_images=False)
        ep = run_expert_episode(env, 0, keep_images=False, regrasp_fraction=1.0)
    finally:
        env.close()
    assert clean.success and clean.regrasps == 0 and clean.skipped == 0
    assert ep.success and ep.regrasps == 1
    assert 20 < ep.skipped < 60  # approach, descent and close of the miss, not recorded
    grip = ep.actions[:, 6]
    assert grip[0] == 1.0  # the first recorded step lifts the (empty) gripper
    changes = np.flatnonzero(np.diff(grip)).tolist()
    assert len(changes) == 3 and changes[0] < 8  # reopen within a few steps, close again, release
    assert grip[changes[0] + 1] == 0.0 and grip[changes[1] + 1] == 1.0
    assert len(ep.states) == len(ep.actions) and ep.states[0, 6] < clean.states[0, 6]  # fingers closed, not open
    assert not ep.images  # keep_images=False
    d = [planned_miss(s, 0.25) for s in range(400)]
    assert 0.18 < np.mean([v > 0 for v in d]) < 0.32
    assert all(v == 0 or MISS_RANGE[0] <= v <= MISS_RANGE[1] for v in d)
    assert d == [planned_miss(s, 0.25) for s in range(400)] and planned_miss(0, 0.0) == 0.0
    for bad in (-0.1, 1.5, True):
        with pytest.raises(CollectConfigError, match="regrasp_fraction is the share of episodes"):
            collect_demos(n_episodes=1, out="/nonexistent/never-made", regrasp_fraction=bad)


def test_aim_noise_is_refused_for_meta_world():
    from anchoralign.data.collect import run_collect

    for key in ("aim_noise", "dart_noise", "regrasp_fraction"):
        with pytest.raises(CollectConfigError, match=f"{key} is the tabletop expert's.*Meta-World's experts have none"):
            run_collect({"benchmark": {"name": "metaworld"}, "n_episodes": 1, key: 0.02})
