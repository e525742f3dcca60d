"""The rollout runner and results on a tiny fake env (no MuJoCo): chunks, crashes, workers, errors."""

from __future__ import annotations

import json
import os
from types import SimpleNamespace

import numpy as np
import pytest

from anchoralign.evaluation.benchmarks import BenchmarkError, BenchmarkSpec, load_benchmark
from anchoralign.evaluation.reference_policies import CheckpointError, RandomPolicy
from anchoralign.evaluation.results import EpisodeRecord, Results, build_cells, make_results, summarize
from anchoralign.evaluation.runner import RolloutConfig, episode_specs, evaluate, run_episode, run_specs
from anchoralign.sim.perturbations import EpisodeSpec


class LineEnv:
    """Walk along x: success once the summed dx reaches `goal`. Episode 2 of axis 'crash' raises;
    episode 1 of axis 'die' kills the worker process (only ever run inside a worker)."""

    def __init__(self, goal: float = 3.0, max_steps: int = 20):
        self.goal, self.max_steps = goal, max_steps
        self.x, self.t = 0.0, 0
        self.params = {}
        self.instruction = "walk"

    def _obs(self):
        return SimpleNamespace(images={"front": np.full((4, 4, 3), self.t, np.uint8)}, proprio=np.zeros(8),
                               instruction=self.instruction)

    def reset_episode(self, spec):
        if spec.axis == "die" and spec.episode == 1:
            os._exit(3)
        self.x, self.t, self.spec = 0.0, 0, spec
        self.params = {"level": spec.level}
        return self._obs()

    def step(self, a):
        if self.spec.axis == "crash" and self.spec.episode == 2 and self.t == 3:
            raise RuntimeError("simulated physics blow-up")
        self.x += float(a[0])
        self.t += 1
        success = self.x >= self.goal
        return self._obs(), success, self.t >= self.max_steps

    def make_expert(self):
        return ConstPolicy(1.0, 1)

    def close(self):
        pass


def make_line_env(**kw):
    return LineEnv(**kw)


class ConstPolicy:
    def __init__(self, dx: float, chunk: int, dim: int = 7):
        self.dx, self.chunk_size, self.dim, self.queries = dx, chunk, dim, 0

    def reset(self):
        pass

    def act_chunk(self, obs):
        self.queries += 1
        a = np.zeros((self.chunk_size, self.dim))
        a[:, 0] = self.dx
        return a


def _bench(axes, episodes=4, **kw):
    return BenchmarkSpec(
        name="line", env={"_target_": "test_eval_runner.make_line_env", **kw}, suites=["s"],
        axes=axes, episodes_per_cell=episodes, valid_axes=("clean", "crash", "die", "a", "b"),
    )


def test_open_loop_chunk_and_replan_counts():
    env = LineEnv(goal=10.0, max_steps=12)
    spec = EpisodeSpec("s", "clean", 0, 0, 1)
    p = ConstPolicy(1.0, chunk=8)
    out = run_episode(env, p, spec, RolloutConfig(replan_every=None))
    assert out.record.success and out.record.steps == 10 and p.queries == 2  # 8 + 2 of the second chunk
    p = ConstPolicy(1.0, chunk=8)
    out = run_episode(env, p, spec, RolloutConfig(replan_every=3))
    assert out.record.steps == 10 and p.queries == 4  # 3+3+3+1
    with pytest.raises(ValueError, match="replan_every"):
        RolloutConfig(replan_every=0)


def test_failure_at_horizon_and_params_recorded():
    env = LineEnv(goal=100.0, max_steps=7)
    out = run_episode(env, ConstPolicy(1.0, 1), EpisodeSpec("s", "a", 4, 0, 1), RolloutConfig())
    assert not out.record.success and out.record.steps == 7 and out.record.params == {"level": 4}


def test_crashing_episode_is_recorded_and_others_go_on():
    bench = _bench({"clean": [0], "crash": [1]}, episodes=4, goal=5.0)
    specs = episode_specs(bench)
    outs = run_specs(bench, lambda env: ConstPolicy(1.0, 2), specs, RolloutConfig(), workers=1, progress=False)
    recs = {(o.record.axis, o.record.episode): o.record for o in outs}
    assert len(recs) == 8
    bad = recs[("crash", 2)]
    assert not bad.success and "simulated physics blow-up" in bad.error and bad.steps == 3
    assert all(r.success for k, r in recs.items() if k != ("crash", 2))
    res = make_results("line", "const", 4, [o.record for o in outs], [c.key for c in bench.cells])
    assert res.cell("s", "crash", 1).success_rate == 0.75 and res.cell("s", "crash", 1).errors == 1


def _two_workers(start_method):
    bench = _bench({"clean": [0], "die": [1]}, episodes=3)
    specs = episode_specs(bench)
    outs = run_specs(bench, _expert_factory, specs, RolloutConfig(), workers=2, start_method=start_method,
                     progress=False)
    recs = {(o.record.axis, o.record.episode): o.record for o in outs}
    assert len(recs) == 6
    assert not recs[("die", 1)].success and "worker process died" in recs[("die", 1)].error
    assert all(recs[("clean", k)].success for k in range(3)) and recs[("die", 0)].success


@pytest.mark.subprocess
def test_two_workers_and_a_dead_worker_is_survived():
    _two_workers("fork")  # fork: fast here (no GL in the fake env); the product default is spawn


@pytest.mark.subprocess
@pytest.mark.slow
def test_two_workers_spawn():
    _two_workers("spawn")


def _expert_factory(env):
    return env.make_expert()


def test_evaluate_writes_results_and_validates_policy(tmp_path):
    bench = _bench({"clean": [0], "a": [1, 3]}, episodes=3)
    res = evaluate("expert", bench, out_dir=tmp_path, progress=False)
    d = json.loads((tmp_path / "results.json").read_text())
    assert set(d) >= {"benchmark", "checkpoint", "episodes_per_cell", "cells", "summary"}
    assert [(c["axis"], c["level"]) for c in d["cells"]] == [("clean", 0), ("a", 1), ("a", 3)]
    assert set(d["cells"][0]) >= {"suite", "axis", "level", "success_rate", "episodes", "alignment"}
    assert res.summary["pooled"] == 1.0 and (tmp_path / "results.md").read_text().count("| s |") == 3
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 9
    assert (tmp_path / "radar.png").stat().st_size > 1000  # one axis: drawn as bars
    with pytest.raises(CheckpointError, match="expected \\[chunk_size, 7\\]"):
        evaluate(ConstPolicy(1.0, 2, dim=4), bench, progress=False)
    with pytest.raises(CheckpointError, match="does not exist"):
        evaluate("/no/such/model.ckpt", bench, progress=False)
    bad = ConstPolicy(1.0, 2)
    bad.action_dim = 14
    with pytest.raises(CheckpointError, match="14-D"):
        evaluate(bad, bench, progress=False)


def test_benchmark_config_errors():
    with pytest.raises(BenchmarkError, match="unknown axis 'warp'"):
        _bench({"warp": [1]})
    with pytest.raises(BenchmarkError, match="level 6"):
        _bench({"a": [6]})
    with pytest.raises(BenchmarkError, match="only level 0"):
        _bench({"clean": [2]})
    with pytest.raises(BenchmarkError, match="unknown benchmark 'nope'"):
        load_benchmark("nope")
    with pytest.raises(BenchmarkError, match="install"):
        b = _bench({"clean": [0]})
        b.requires = ["surely_not_a_module_xyz"]
        b.install_hint = "pip install xyz"
        b.check_requirements()


def test_shipped_benchmarks_load_with_inherited_env():
    plus = load_benchmark("tabletop_plus")
    assert plus.env["_target_"].endswith("make_tabletop_env")
    assert {a for a in plus.axes} == {"clean", "camera", "robot_init", "language_rewrite", "lighting", "background",
                                      "sensor_noise", "layout"}
    assert all(plus.axes[a] == [1, 2, 3, 4, 5] for a in plus.axes if a != "clean")
    pro = load_benchmark("tabletop_pro", episodes=3)
    assert pro.episodes_per_cell == 3 and set(pro.axes) == {"clean", "language_rephrase", "object_swap", "position_swap"}
    # paired design: episode k has the same seed in every cell, different seeds across k
    specs = episode_specs(pro)
    seeds = {(s.axis, s.level, s.episode): s.seed for s in specs}
    assert seeds[("object_swap", 5, 1)] == seeds[("clean", 0, 1)] != seeds[("clean", 0, 2)]


def test_summary_pooled_vs_mean_over_cells():
    recs = [EpisodeRecord("s", "clean", 0, i, i, True, 5) for i in range(4)]
    recs += [EpisodeRecord("s", "camera", 1, i, i, i < 1, 5) for i in range(4)]  # 0.25
    recs += [EpisodeRecord("t", "camera", 1, i, i, i < 1, 5) for i in range(2)]  # 0.5
    recs += [EpisodeRecord("s", "language_rewrite", 2, i, i, True, 5) for i in range(2)]
    cells = build_cells(recs)
    s = summarize(cells)
    assert s["pooled"] == pytest.approx(8 / 12)
    assert s["mean_over_cells"] == pytest.approx((1 + 0.25 + 0.5 + 1) / 4)
    assert s["per_axis"]["camera"]["success_rate"] == pytest.approx(2 / 6)
    assert s["axis_mean"] == pytest.approx((2 / 6 + 1) / 2)
    assert s["robust_avg"] == pytest.approx(2 / 6)  # language axes left out
    assert s["drop"]["camera"] == pytest.approx(1 - 2 / 6) and s["retention"]["camera"] == pytest.approx(2 / 6)
    r = Results.from_dict(Results("b", "c", 4, cells, s).to_dict())
    assert r.cell("t", "camera", 1).success_rate == 0.5


def test_random_policy_is_seeded_and_in_range():
    p, q = RandomPolicy(seed=3), RandomPolicy(seed=3)
    p.reset(), q.reset()
    a, b = p.act_chunk(None), q.act_chunk(None)
    assert np.array_equal(a, b) and a.shape == (1, 7)
    assert np.all(np.abs(a[:, :6]) <= 1) and set(np.unique(a[:, 6])) <= {0.0, 1.0}


class CrashingExpert:
    """The tabletop expert, except that episode `bad` emits NaN on its 3rd step (the env raises)."""

    chunk_size = 1

    def __init__(self, env, bad=1):
        self.expert, self.bad, self.episode, self.t = env.make_expert(), bad, -1, 0

    def reset(self):
        self.expert.reset()
        self.episode += 1
        self.t = 0

    def act_chunk(self, obs):
        self.t += 1
        a = self.expert.act_chunk(obs)
        return np.full_like(a, np.nan) if self.episode == self.bad and self.t == 3 else a


@pytest.mark.mujoco
@pytest.mark.rollout
@pytest.mark.slow
def test_real_env_crash_is_recorded_and_the_rebuilt_env_renders_right():
    from anchoralign.evaluation.benchmarks import load_benchmark

    bench = load_benchmark("tabletop", episodes=3)
    bench.env = {**bench.env, "max_steps": 150}
    specs = episode_specs(bench, videos_per_cell=3)
    made = []

    def factory(env):
        made.append(env)
        return CrashingExpert(env, bad=1) if len(made) == 1 else env.make_expert()

    outs = run_specs(bench, factory, specs, RolloutConfig(), workers=1, progress=False)
    r = [o.record for o in outs]
    assert [x.success for x in r] == [True, False, True] and "ValueError" in r[1].error and r[1].steps == 2
    assert len(made) == 2  # a fresh env after the crash
    fresh = bench.make_env()
    try:
        first = fresh.reset_episode(specs[2]).images
        assert np.array_equal(outs[2].frames[0], np.concatenate([first["front"], first["wrist"]], axis=1))
    finally:
        fresh.close()


def test_progress_flags_become_rates_per_cell_and_a_table():
    flags = [dict(reached=True, lifted=True, min_target_dist=0.01), dict(reached=True, lifted=False, min_target_dist=0.03),
             dict(reached=False, lifted=False, min_target_dist=0.20), dict(reached=False, lifted=False, min_target_dist=0.10)]
    recs = [EpisodeRecord("s", "clean", 0, i, i, i == 0, 5, progress=f) for i, f in enumerate(flags)]
    recs += [EpisodeRecord("s", "camera", 1, 0, 0, False, 5, progress=dict(reached=True, lifted=False, min_target_dist=0.02))]
    cells = build_cells(recs, order=[("s", "clean", 0), ("s", "camera", 1)])
    assert cells[0].progress == pytest.approx({"reached": 0.5, "lifted": 0.25, "min_target_dist": 0.085})
    assert cells[1].progress == pytest.approx({"lifted": 0.0, "min_target_dist": 0.02, "reached": 1.0})
    s = summarize(cells)
    assert s["progress"]["reached"] == pytest.approx(3 / 5) and s["progress"]["lifted"] == pytest.approx(1 / 5)
    md = Results("b", "c", 4, cells, s).to_markdown()
    assert "| suite | axis | level | lifted | min_target_dist | reached |" in md and "| s | clean | 0 | 0.250 | 0.085 | 0.500 |" in md
    assert Results.from_dict(Results("b", "c", 4, cells, s).to_dict()).cells[0].progress == cells[0].progress


@pytest.mark.rollout
@pytest.mark.mujoco
def test_tabletop_progress_tells_a_standing_arm_from_the_expert():
    """The expert reaches, touches and lifts its target and touches nothing else; an arm that
    never moves reaches nothing."""
    bench = load_benchmark("tabletop", episodes=1)
    bench.env = {**bench.env, "max_steps": 150}
    specs = episode_specs(bench, videos_per_cell=0)
    still = run_specs(bench, lambda env: ConstPolicy(0.0, 8), specs, RolloutConfig(max_steps=10), workers=1, progress=False)
    expert = run_specs(bench, _expert_factory, specs, RolloutConfig(), workers=1, progress=False)
    e, z = expert[0].record, still[0].record
    assert e.success and e.progress["reached"] and e.progress["touched"] and e.progress["lifted"]
    assert not e.progress["wrong_object"] and e.progress["min_target_dist"] < 0.04
    assert not e.progress["regrasped"] and not z.progress["regrasped"]  # one close; none
    assert not z.success and not z.progress["reached"] and not z.progress["lifted"] and z.progress["min_target_dist"] > 0.05


@pytest.mark.mujoco
def test_regrasped_counts_a_second_close_of_the_gripper():
    """`regrasped` turns true when the gripper command closes a second time after opening, not while it
    stays closed, and a new episode starts it false again."""
    from anchoralign.sim.perturbations.tabletop import TabletopEvalConfig, TabletopEvalEnv

    env = TabletopEvalEnv(TabletopEvalConfig(image_size=16))
    still = np.zeros(7, np.float32)
    closed = still.copy()
    closed[6] = 1.0
    try:
        env.reset_episode(EpisodeSpec("tabletop", "clean", 0, 0, 0))
        seen = []
        for a in [closed] * 3 + [still] * 2 + [closed] * 2:
            env.step(a)
            seen.append(env.progress["regrasped"])
        assert seen == [False] * 5 + [True] * 2
        env.reset_episode(EpisodeSpec("tabletop", "clean", 0, 1, 0))
        for a in [still, closed, closed, closed]:
            env.step(a)
        assert not env.progress["regrasped"]
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.mujoco
def test_rollout_speed_benchmark_rolls_the_same_episodes_both_ways(capsys):
    """The benchmark's two ways (every frame rendered and a second pass for the language reading, against
    frames when read and the query's own pass) take the same actions: same steps, success and alignment."""
    from anchoralign.benchmarks.rollout_speed import WAYS, main

    rows = main(["--episodes", "1"])
    assert [r["way"] for r in rows] == list(WAYS)
    assert rows[0]["steps"] == rows[1]["steps"] > 0 and rows[0]["same_outcome"] == 1
    assert all(r["ms_per_step"] > 0 for r in rows)
    assert "speed-up" in capsys.readouterr().out
