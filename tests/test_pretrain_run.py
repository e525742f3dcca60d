"""`python train.py +experiment=pretrain_vlm` end to end on a 16-scene corpus it renders itself: the record's
validation curve, resuming an interrupted run (one process), and the recipe's two DDP processes (trainer=ddp_cpu)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from _runs import REPO, run

pytestmark = [pytest.mark.subprocess, pytest.mark.mujoco]


def _tiny(run_dir: Path, corpus: Path, steps: int) -> list[str]:
    """The pretraining command at test size: 32 px, no conv stem, 2 tower steps, a validation every 2 steps."""
    return [REPO / "train.py", "+experiment=pretrain_vlm", f"hydra.run.dir={run_dir}", f"pretrain.corpus_dir={corpus}",
            "pretrain.n_scenes=16", "pretrain.heldout_fraction=0.25", "pretrain.image_size=32", "pretrain.patch_size=8",
            "pretrain.conv_stem=null", "pretrain.coord_channels=false", "pretrain.tower_steps=2", "pretrain.warmup_steps=1",
            "pretrain.scenes_per_batch=2", "pretrain.val_generate_items=8", "pretrain.max_eval_questions=16",
            "pretrain.progress=false", f"trainer.max_steps={steps}", "trainer.val_check_interval=2",
            "trainer.limit_val_batches=1", "callbacks.model_checkpoint.every_n_train_steps=2", "callbacks.progress_bar=null",
            "logger=none"]


def _metrics(run_dir: Path) -> dict:
    return json.loads((run_dir / "metrics.json").read_text())


def test_pretraining_records_its_curve_and_an_interrupted_run_resumes_with_it(tmp_path: Path) -> None:
    corpus, rd = tmp_path / "vqa", tmp_path / "run"
    run(_tiny(rd, corpus, steps=4) + ["trainer=default"], timeout=600)  # one process (the recipe runs two)
    m = _metrics(rd)
    assert (m["steps"], m["tower_steps"], m["processes"], m["scenes_per_step"], m["batches_per_epoch"]) == (4, 2, 1, 2, 6)
    assert [(p["step"], p["lm_steps"]) for p in m["curve"]] == [(2, 0), (4, 2)]
    for p in m["curve"]:  # the LM's greedy answers are scored once it trains; the dense read-outs always
        assert 0.0 <= p["accuracy"] <= 1.0 and p["questions"] == 8 and set(p["per_type"]) <= set(m["per_type"])
        assert {"colour", "kind", "object_shape", "object_colour"} <= set(p["dense_accuracy"])
    assert (rd / "export" / "backbone" / "model.safetensors").is_file() and (rd / "checkpoints" / "last.ckpt").is_file()
    first = m["curve"]

    # the same command with a longer schedule in the same run directory continues from last.ckpt: the curve
    # it writes starts with the first run's points, read back from the checkpoint
    r = run(_tiny(rd, corpus, steps=6) + ["trainer=default"], timeout=600)
    assert "continuing from it" in r.stdout + r.stderr + (rd / "pretrain_vlm.log").read_text()
    m = _metrics(rd)
    assert m["steps"] == 6 and m["curve"][:2] == first and [p["step"] for p in m["curve"]] == [2, 4, 6]


@pytest.mark.ddp
def test_pretraining_on_two_ddp_processes_splits_the_corpus_and_rank_zero_writes_the_asset(tmp_path: Path) -> None:
    corpus, rd = tmp_path / "vqa", tmp_path / "run"
    run(_tiny(rd, corpus, steps=4), timeout=900)  # the recipe's trainer: trainer=ddp_cpu
    m = _metrics(rd)
    # 12 train scenes: one process takes 6 batches of 2 an epoch (above); each of two takes 3, from its half
    assert (m["processes"], m["scenes_per_step"], m["steps"], m["batches_per_epoch"]) == (2, 4, 4, 3)
    assert m["train_scenes"] == 12 and [p["step"] for p in m["curve"]] == [2, 4]
    assert (rd / "export" / "backbone" / "model.safetensors").is_file()
    assert (rd / "eval" / "vqa" / "results.json").is_file()
