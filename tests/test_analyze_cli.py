"""`analyze.py` end to end: the ground-truth diagnostic through the real CLI, and the cka /
probes / diagnostic runners on a real (random-init) tiny VLM policy built in the test."""

import json
import os
import subprocess
import sys
from functools import partial

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from anchoralign.analysis import loading
from anchoralign.analysis.run import main as run_main
from anchoralign.data.lerobot.writer import LeRobotWriter

TASKS = ["pick the red cube and place it on the plate", "pick the blue mug and place it on the plate",
         "pick the green bowl and place it on the plate", "pick the red mug and place it on the plate"]


def _episode(rng, T=40):
    a = np.zeros((T, 7), np.float32)
    a[:, :3] = np.repeat(rng.normal(size=(T // 8, 3)), 8, axis=0) * 0.5
    a[:, 3:6] = np.repeat(rng.normal(size=(T // 8, 3)), 8, axis=0) * 0.02
    t_p, t_r = int(rng.integers(10, 14)), int(rng.integers(26, 30))
    a[t_p:t_r, 6] = 1.0
    states = np.cumsum(np.concatenate([a[:, :6] * 0.05, np.zeros((T, 2))], 1), 0).astype(np.float32)
    yy, xx = np.mgrid[0:64, 0:64]
    frames = np.stack([np.stack([(xx * 3 + 5 * t) % 255, (yy * 3 + 3 * t) % 255, np.full_like(xx, 40 * (t % 6))], -1)
                       for t in range(T)]).astype(np.uint8)
    return a, states, frames


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("ds") / "tabletop"
    rng = np.random.default_rng(0)
    cams = {"observation.images.front": (64, 64), "observation.images.wrist": (64, 64)}
    with LeRobotWriter(root, cams, fps=20, codec="h264", crf=20) as w:
        for e in range(8):
            a, s, f = _episode(rng)
            w.add_episode(TASKS[e % 4], s, a, {"observation.images.front": f, "observation.images.wrist": f[:, ::-1]})
    return root


def _compose(overrides):
    conf = os.path.join(os.path.dirname(__file__), "..", "conf")
    with initialize_config_dir(config_dir=os.path.abspath(conf), version_base="1.3"):
        return compose(config_name="analyze", overrides=overrides)


@pytest.mark.subprocess
def test_cli_ground_truth_diagnostic_is_100_percent(dataset, tmp_path, repo_root):
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa", OMP_NUM_THREADS="1")
    out = tmp_path / "run"
    cmd = [sys.executable, str(repo_root / "analyze.py"), "analysis=diagnostic", "ckpt=ground_truth", "data=lerobot",
           f"data.root={dataset}", f"hydra.run.dir={out}", "analysis.max_episodes=null"]
    p = subprocess.run(cmd, cwd=repo_root, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    res = json.loads((out / "results.json").read_text())
    axes = res["models"]["ground_truth"]["dataset"]["axes"]
    assert set(axes) == {"direction", "task_completion", "grasp", "orientation"}
    for name, a in axes.items():
        assert a["frames"] > 0, name
        assert a["action_accuracy"] == 1.0 and a["language_accuracy"] == 1.0 and a["alignment"] == 1.0, (name, a)
    assert axes["grasp"]["frames"] == 8 * 30
    assert (out / "results.md").is_file() and (out / "diagnostic_axes.png").is_file()
    assert any((out / "tb").iterdir())


@pytest.fixture(scope="module")
def tiny_models(dataset):
    """Two policies on a random-init tiny VLM with LoRA (B = 0: identical to the base at init)."""
    from anchoralign.data.lerobot.reader import LeRobotSource
    from anchoralign.data.normalize import NormStats
    from anchoralign.models.backbones.factory import tiny_vlm
    from anchoralign.models.heads import BridgeAttentionHead
    from anchoralign.models.policy import VLAPolicy

    torch.manual_seed(0)
    src = LeRobotSource(root=dataset)
    stats = NormStats.from_source(src)
    bb = tiny_vlm(pretrained=False, lora={"enabled": True, "r": 4, "alpha": 8}, seed=0)
    pol = VLAPolicy(bb, partial(BridgeAttentionHead, chunk_size=8, hidden_dim=32), num_action_queries=4, finetune="lora")
    return [loading.LoadedModel("tiny", pol.eval(), stats, path="memory")]


def _patch_models(monkeypatch, models):
    monkeypatch.setattr(loading, "load_models", lambda ckpt, device="cpu": models)


def test_cka_runner_self_is_one_random_is_low(dataset, tiny_models, tmp_path, monkeypatch):
    _patch_models(monkeypatch, tiny_models)
    cfg = _compose(["analysis=cka", "ckpt=memory", "data=lerobot", f"data.root={dataset}", f"+out_dir={tmp_path}",
                    "analysis.max_episodes=4", "analysis.frames_per_episode=4"])
    res = run_main(cfg)
    per = res.data["models"]
    assert per["tiny"]["reference"] == "adapters_disabled"
    assert all(v == pytest.approx(1.0, abs=1e-6) for v in per["tiny"]["per_layer"])  # untrained LoRA = pretrained
    assert per["random_init_vs_pretrained"]["mean"] < 0.9
    assert len(per["tiny"]["per_layer"]) == tiny_models[0].backbone.num_layers
    assert (tmp_path / "cka_per_layer.png").is_file()


@pytest.mark.slow  # a few forward passes of a tiny VLM per layer probe; about a minute on a busy 2-core box
def test_probes_runner_reports_every_layer(dataset, tiny_models, tmp_path, monkeypatch):
    _patch_models(monkeypatch, tiny_models)
    cfg = _compose(["analysis=probes", "ckpt=memory", "data=lerobot", f"data.root={dataset}", f"+out_dir={tmp_path}",
                    "analysis.frames_per_episode=8"])
    res = run_main(cfg)
    r = res.data["models"]["tiny"]
    L = tiny_models[0].backbone.num_layers
    assert len(r["action_r2"]) == L and all(np.isfinite(r["action_r2"]))
    assert r["held_out_instructions"]  # 4 tasks -> one held out
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["models"]["tiny"]["peak_r2_layer"] >= 1


@pytest.mark.slow  # greedy generation for every axis
def test_diagnostic_runner_with_a_real_language_head(dataset, tiny_models, tmp_path, monkeypatch):
    _patch_models(monkeypatch, tiny_models)
    cfg = _compose(["analysis=diagnostic", "ckpt=memory", "data=lerobot", f"data.root={dataset}", f"+out_dir={tmp_path}",
                    "analysis.max_episodes=1", "analysis.max_frames_per_axis=3", "analysis.max_new_tokens=2"])
    res = run_main(cfg)
    axes = res.data["models"]["tiny"]["dataset"]["axes"]
    for a in axes.values():  # an untrained model: defined numbers, not a pass
        assert a["frames"] > 0 and 0.0 <= a["action_accuracy"] <= 1.0 and a["language_unparsed"] is not None
    cfg2 = _compose(["analysis=diagnostic", "ckpt=memory", "data=lerobot", f"data.root={dataset}",
                     f"+out_dir={tmp_path / 'ah'}", "analysis.max_episodes=1", "analysis.max_frames_per_axis=4",
                     "analysis.language_probe=align_head"])
    res2 = run_main(cfg2)
    assert list(res2.data["models"]["tiny"]["dataset"]["axes"]) == ["direction"]


def test_unknown_mode_and_missing_dataset_are_named(tmp_path, tiny_models, monkeypatch):
    _patch_models(monkeypatch, tiny_models)
    cfg = _compose(["analysis=diagnostic", "ckpt=memory", "analysis.mode=sideways", f"+out_dir={tmp_path}"])
    with pytest.raises(ValueError, match="dataset \\| rollout \\| both"):
        run_main(cfg)
    cfg = _compose(["analysis=cka", "ckpt=memory", f"+out_dir={tmp_path}"])
    with pytest.raises(ValueError, match="no dataset"):
        run_main(cfg)
