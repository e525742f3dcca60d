"""experiments/grasp_trace.py: the per-episode trace of a locator policy's answer and gripper."""

import json

import numpy as np
import pytest
import torch


def _rec(success, progress, eef, target, answer, first=None, grip_at=1):
    log = [{"t": 0, "eef": [0.0, 0.0, 1.0], "target": target, "answer": first or answer, "grip": 0.0}]
    log += [{"t": 4 * i, "eef": eef, "target": target, "answer": answer, "grip": float(i >= grip_at)} for i in (1, 2)]
    return {"episode": 0, "success": success, "progress": progress, "log": log}


def test_summary_groups_by_furthest_stage_and_measures_at_the_first_close():
    from experiments.grasp_trace import close_distances, stage, summarize

    ok = _rec(True, {"reached": True, "touched": True, "lifted": True}, [0.01, 0.0, 0.85], [0.0, 0.0, 0.84],
              [0.0, 0.03, 0.0, 0.5, 0.5], first=[0.04, 0.0, 0.0, 0.5, 0.5])
    d = close_distances(ok)
    assert d["first_answer"] == pytest.approx(4.0) and d["answer"] == pytest.approx(3.0)
    assert d["gripper_to_answer"] == pytest.approx(np.hypot(1, 3)) and d["gripper_to_target"] == pytest.approx(1.0)
    assert d["height_above_target"] == pytest.approx(1.0)
    touched = _rec(False, {"reached": False, "touched": True, "lifted": False}, [0.0, 0.0, 0.9], [0.0, 0.0, 0.84],
                   [0.0, 0.0, 0.0, 0.5, 0.5])
    never = _rec(False, {}, [0.0, 0.0, 0.9], [0.0, 0.0, 0.84], [0.0, 0.0, 0.0, 0.5, 0.5], grip_at=9)
    assert [stage(r) for r in (ok, touched, never)] == ["success", "touched", "none"]
    assert close_distances(never) is None
    table = summarize([ok, touched, never])
    assert table.startswith("3 episodes, 1 successes")
    assert "| success | 1 | 1 | 4.00 | 3.00 | 3.16 | 1.00 | 1.00 |" in table
    assert "| none | 1 | 0 | nan |" in table and "| all | 3 | 2 |" in table


def test_summarize_reads_jsonl_shards(tmp_path):
    from experiments.grasp_trace import main

    rec = _rec(True, {"lifted": True}, [0.0, 0.0, 0.85], [0.0, 0.0, 0.84], [0.0, 0.0, 0.0, 0.5, 0.5])
    for name in ("a.jsonl", "b.jsonl"):
        (tmp_path / name).write_text(json.dumps(rec) + "\n")
    assert main(["--summarize", str(tmp_path / "a.jsonl"), str(tmp_path / "b.jsonl")]).startswith("2 episodes, 2 successes")


@pytest.mark.mujoco
def test_trace_records_every_query_of_a_rollout():
    """A stub policy that stands still: one record per query, the target's true position, the answer it holds."""
    from experiments.grasp_trace import trace_episode
    from anchoralign.evaluation.benchmarks import load_benchmark
    from anchoralign.evaluation.runner import episode_specs

    class Still:
        episode_answer = None

        def reset(self):
            self.episode_grounding = torch.tensor([[1.0, 2.0, 0.5, 3.0, 4.0]])

        def act_chunk(self, obs):
            return np.zeros((4, 7), np.float32)

    bench = load_benchmark("tabletop", episodes=1)
    env = bench.make_env()
    try:
        env.max_steps = 10
        rec = trace_episode(env, Still(), episode_specs(bench)[0], replan_every=4)
        target = env.base_env.object_pos(env.scene.target)
    finally:
        env.close()
    assert rec["steps"] == 10 and [e["t"] for e in rec["log"]] == [0, 4, 8] and not rec["success"]
    assert rec["log"][0]["answer"] == pytest.approx([0.1, 0.2, 0.05, 0.3, 0.4])  # answer units -> metres
    np.testing.assert_allclose(rec["log"][-1]["target"], target, atol=1e-4)
