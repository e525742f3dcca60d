"""`eval.py` end to end (Hydra composition of conf/eval.yaml), and its bad-input errors before any rollout."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir


def _cfg(conf_dir, tmp_path, *overrides):
    with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
        cfg = compose(config_name="eval", overrides=["progress=false", *overrides])
    cfg = cfg.copy()
    from omegaconf import open_dict

    with open_dict(cfg):
        cfg.out_dir = str(tmp_path)  # outside a Hydra app the run dir comes from here
    return cfg


@pytest.mark.mujoco
@pytest.mark.rollout
@pytest.mark.timeout(900)
def test_expert_on_tabletop_writes_the_run_dir(conf_dir, tmp_path):
    from anchoralign.evaluation.run import main

    res = main(_cfg(conf_dir, tmp_path, "ckpt=expert", "benchmark=tabletop", "episodes=1", "videos_per_cell=1"))
    out = tmp_path / "eval" / "tabletop"
    d = json.loads((out / "results.json").read_text())
    assert d["benchmark"] == "tabletop" and d["checkpoint"] == "expert" and d["episodes_per_cell"] == 1
    assert d["cells"][0]["episodes"] == 1 and d["cells"][0]["success_rate"] == res.summary["pooled"] == 1.0
    assert (out / "results.md").exists() and len(list((out / "videos").glob("*.mp4"))) == 1
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["ckpt=/no/such/run/last.ckpt"], "does not exist"),
        (["ckpt=expert", "benchmark=tabletop_plus", "+benchmark.axes.warp=[1]"], "unknown axis 'warp'"),
        (["ckpt=expert", "benchmark=tabletop_plus", "benchmark.axes.camera=[1,7]"], "level 7"),
        (["ckpt=expert", "episodes=0"], "episodes must be >= 1"),
        ([], "ckpt"),
    ],
)
def test_bad_input_fails_before_rollout(conf_dir, tmp_path, monkeypatch, overrides, message):
    from anchoralign.evaluation import benchmarks
    from anchoralign.evaluation.run import main

    def no_env(self):
        raise AssertionError("an env was built before the input was checked")

    monkeypatch.setattr(benchmarks.BenchmarkSpec, "make_env", no_env)
    with pytest.raises(Exception, match=message.replace("[", "\\[")):
        main(_cfg(conf_dir, tmp_path, *overrides))
    assert not list(tmp_path.rglob("results.json"))


def test_eval_runs_on_its_num_threads(conf_dir, tmp_path, monkeypatch):
    """eval.py sets torch's threads (conf/eval.yaml num_threads: 1) before any model is built: in-process
    rollouts on 2 busy cores ran ~3.5x slower per policy query on torch's default 2 threads."""
    import torch

    from anchoralign.evaluation import run, vqa

    before = torch.get_num_threads()
    seen = {}
    monkeypatch.setattr(vqa, "run_vqa_benchmark", lambda cfg: seen.setdefault("threads", torch.get_num_threads()))
    try:
        torch.set_num_threads(2)
        run.main(_cfg(conf_dir, tmp_path, "benchmark=vqa"))
        assert seen["threads"] == 1
        seen.clear()
        torch.set_num_threads(2)
        run.main(_cfg(conf_dir, tmp_path, "benchmark=vqa", "num_threads=null"))  # null: torch's own
        assert seen["threads"] == 2
    finally:
        torch.set_num_threads(before)


def test_vqa_dispatches_to_its_runner(conf_dir, tmp_path, monkeypatch):
    from anchoralign.evaluation import run, vqa

    seen = {}
    monkeypatch.setattr(vqa, "run_vqa_benchmark", lambda cfg: seen.setdefault("bench", cfg.benchmark.name))
    assert run.main(_cfg(conf_dir, tmp_path, "benchmark=vqa")) == "vqa" and seen["bench"] == "vqa"


@pytest.mark.subprocess
def test_cli_unknown_benchmark_message(repo_root, tmp_path):
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    r = subprocess.run([sys.executable, str(repo_root / "eval.py"), "ckpt=expert", "benchmark=nope",
                        f"hydra.run.dir={tmp_path}"], cwd=repo_root, env=env, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode != 0 and "benchmark/nope" in r.stderr and "tabletop_plus" in r.stderr


@pytest.mark.subprocess
@pytest.mark.mujoco
@pytest.mark.rollout
@pytest.mark.slow
def test_cli_expert_and_random(repo_root, tmp_path):
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa"}
    for ckpt, eps, rate in (("expert", 3, 1.0), ("random", 2, 0.0)):
        r = subprocess.run([sys.executable, str(repo_root / "eval.py"), f"ckpt={ckpt}", "benchmark=tabletop",
                            f"episodes={eps}", "workers=2", f"hydra.run.dir={tmp_path / ckpt}"], cwd=repo_root,
                           env=env, capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        d = json.loads((tmp_path / ckpt / "eval" / "tabletop" / "results.json").read_text())
        assert d["cells"][0]["success_rate"] == rate and d["workers"] == 2
