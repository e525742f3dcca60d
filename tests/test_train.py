"""`train.py` end to end on a tiny on-disk dataset: every experiment for 3 steps, artefacts, bad input.

Runs are composed in-process from conf/ (the same config tree the CLI composes) to keep them a few
seconds each; one run goes through the real CLI in a subprocess.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import open_dict

from anchoralign.training.run import ConfigError, main as run_main, validate_config

EXPERIMENTS = ["anchor_align", "bc_baseline", "frozen_backbone", "anchor_only", "align_only", "ablation_shuffle",
               "ablation_scatter", "starvla_flow"]
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from anchoralign.testing.lerobot import write_synthetic_dataset

    root = tmp_path_factory.mktemp("data") / "tiny"
    write_synthetic_dataset(root, n_episodes=3, image_size=64, lengths=(10, 14), codec="h264")
    return root


def small(dataset, out, extra=()):
    return [f"data.root={dataset}", "data.collect=null", "data.batch_size=4", "data.num_workers=0",
            "data.val_num_workers=0", "backbone.pretrained=false", "trainer.max_steps=3", "trainer.log_every_n_steps=1",
            "policy.num_action_queries=8", "eval_at_end=false", f"paths.output_dir={out}", f"paths.root_dir={REPO}",
            "callbacks.model_checkpoint.every_n_train_steps=2", "num_threads=1", "callbacks.vqa_retention=null",
            "callbacks.head_warmup.steps=0", f"callbacks.head_warmup.store={out}/warm_starts",
            *extra]  # the warm-up has its own tests (test_head_warmup.py, test_warm_start.py)


def composed(overrides):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        return compose("train", overrides=list(overrides))


def read_scalars(tb_dir: Path) -> dict[str, list[float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tb_dir))
    acc.Reload()
    return {t: [e.value for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}


@pytest.mark.parametrize("exp", EXPERIMENTS)
def test_every_experiment_runs_3_steps(exp, dataset, tmp_path):
    cfg = composed(small(dataset, tmp_path, [f"+experiment={exp}"]))
    m = run_main(cfg)
    assert m["global_step"] == 3
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    assert (tmp_path / "checkpoints" / "step_000002.ckpt").is_file()  # periodic
    for f in ("model.safetensors", "policy.json", "processor.json", "norm_stats.json", "config.yaml"):  # models/artefact.py
        assert (tmp_path / "export" / f).is_file()
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    fin = metrics["final"]
    for k in ("train/loss_action", "train/loss_anchor", "train/loss_align", "train/loss"):
        assert k in fin
    obj = cfg.objective
    expected = fin["train/loss_action"] + obj.lambda_anchor * fin["train/loss_anchor"] + obj.lambda_align * fin["train/loss_align"]
    assert fin["train/loss"] == pytest.approx(expected, rel=1e-4)
    if obj.lambda_anchor == 0:
        assert fin["train/loss_anchor"] == 0.0
    else:
        assert fin["train/loss_anchor"] > 0  # positive after the first updates
    scalars = read_scalars(tmp_path / "tb")
    for k in ("train/loss_action", "train/loss_anchor", "train/loss_align", "train/loss", "train/lr",
              "train/samples_per_s", "train/align_acc"):
        assert k in scalars, k
    assert len(scalars["train/loss"]) == 3
    if exp == "anchor_align":
        assert scalars["train/loss_anchor"][0] < 1e-9  # L_anchor is 0 at step 0 (LoRA B = 0)
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)
    assert ckpt["anchoralign"]["norm_stats"]["action_q01"] and ckpt["anchoralign"]["config"]["ablation"]["name"] == cfg.ablation.name


def test_resume_and_eval_at_end(dataset, tmp_path):
    assert run_main(composed(small(dataset, tmp_path)))["steps_trained"] == 3
    assert torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)["global_step"] == 3  # the final state
    cfg = composed(small(dataset, tmp_path, ["trainer.max_steps=5", "eval_at_end=true", "eval.episodes=1",
                                              "eval.workers=1", "eval.max_steps=8", "eval.videos_per_cell=0",
                                              "eval.progress=false"]))
    m = run_main(cfg)
    assert m["global_step"] == 5 and m["steps_trained"] == 2  # resumed from last.ckpt at step 3
    ev = m["eval"]
    assert ev["episodes"] == 1 and 0.0 <= ev["success_rate"] <= 1.0
    assert (tmp_path / "eval" / "tabletop" / "results.json").is_file()
    assert json.loads((tmp_path / "metrics.json").read_text())["eval"]["benchmark"] == "tabletop"


def test_vqa_retention_curve_lands_in_metrics_json(dataset, tmp_path):
    """The default callbacks score held-out VQA at step 0, every N steps and at the end; a missing
    corpus is rendered first (generate_scenes), and the curve goes into metrics.json."""
    corpus = tmp_path / "vqa"
    keep = ("callbacks.vqa_retention=null", "backbone.pretrained=false")  # the shipped VLM: accuracy > 0 at step 0
    cfg = composed([a for a in small(dataset, tmp_path) if a not in keep] + [
        "callbacks.vqa_retention.every_n_steps=2", f"callbacks.vqa_retention.scorer_kwargs.corpus={corpus}",
        "callbacks.vqa_retention.scorer_kwargs.generate_scenes=20", "callbacks.vqa_retention.scorer_kwargs.max_items=24"])
    m = run_main(cfg)
    assert (corpus / "meta.json").is_file()
    curve = json.loads((tmp_path / "metrics.json").read_text())["vqa_curve"]
    assert [p["step"] for p in curve] == [0, 2, 3] == [p["step"] for p in m["vqa_curve"]]
    assert curve[0]["retention"] == 1.0 and all(0.0 <= p["accuracy"] <= 1.0 for p in curve)
    assert "val/vqa_accuracy" in read_scalars(tmp_path / "tb")


@pytest.mark.parametrize("override,match", [
    ("objective.lambda_anchor=-0.1", "lambda_anchor must be a finite number >= 0"),
    ("objective.lambda_align=-1", "lambda_align must be a finite number >= 0"),
    ("objective.tau=0", "tau must be > 0"),
    ("objective.tau=-0.2", "tau must be > 0"),
    ("data.chunk_size=4", "chunk size mismatch: action_head.chunk_size=8 but data.chunk_size=4"),
    ("action_head._target_=foo.Bar", "unknown action head 'foo.Bar'"),
    ("ablation.name=swap", "unknown ablation 'swap'"),
    ("backbone.lora.enabled=false", "policy.finetune=lora but backbone.lora.enabled=false"),
    ("trainer.max_steps=0", "max_steps must be >= 1"),
    ("objective.label_space=foo", "label_space must be one of"),
])
def test_bad_config_fails_before_training(override, match, tmp_path):
    cfg = composed(small("/nonexistent/data", tmp_path, [override]))
    with pytest.raises(ConfigError, match=match):
        run_main(cfg)
    assert not (tmp_path / "checkpoints").exists()


@pytest.mark.parametrize("override,match", [("action_head=mlp", "action_head/mlp"), ("ablation=swap", "ablation/swap")])
def test_unknown_group_option_is_refused_by_hydra(override, match, tmp_path):
    with pytest.raises(Exception, match=match):
        composed(small("/x", tmp_path, [override]))


def test_default_config_is_valid_and_matches_paper():
    cfg = composed([])
    assert validate_config(cfg) == "policy"
    assert cfg.objective.lambda_anchor == 0.1 and cfg.objective.lambda_align == 0.02 and cfg.objective.tau == 0.15
    assert cfg.action_head.chunk_size == 8 == cfg.data.chunk_size
    assert cfg.optim.lr == 2e-4 and cfg.eval_at_end is True
    assert cfg.ablation.name == "none" and cfg.objective.anchor_layers == "all"


@pytest.mark.slow  # two interpreter start-ups (~20 s); the in-process runs above compose the same config tree
def test_cli_train_py(dataset, tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, MUJOCO_GL="osmesa", PYOPENGL_PLATFORM="osmesa")
    args = [a for a in small(dataset, out) if not a.startswith("paths.")]
    r = subprocess.run([sys.executable, "train.py", "+experiment=anchor_align", *args, f"hydra.run.dir={out}"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert (out / ".hydra" / "config.yaml").is_file() and (out / "checkpoints" / "last.ckpt").is_file()
    assert (out / "tb").is_dir() and (out / "metrics.json").is_file()
    bad = subprocess.run([sys.executable, "train.py", "objective.tau=0", f"hydra.run.dir={tmp_path / 'bad'}"],
                         cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert bad.returncode != 0 and "tau must be > 0" in (bad.stderr + bad.stdout)


def test_task_dispatch(monkeypatch, tmp_path):
    import anchoralign.training.pretrain_vlm as pv

    seen = {}
    monkeypatch.setattr(pv, "run_pretrain", lambda cfg: seen.setdefault("task", cfg.task) and {"ok": 1})
    assert run_main(composed(["+experiment=pretrain_vlm", f"paths.output_dir={tmp_path}"])) == {"ok": 1}
    assert seen["task"] == "pretrain_vlm"
    with pytest.raises(ConfigError, match="unknown task 'finetune'"):
        run_main(composed(["task=finetune", f"paths.output_dir={tmp_path}"]))
