"""The co-training baselines: VQA co-training and Co-training + Knowledge Insulation (FAST tokens).

Gradients: under KI the action head's loss stops at the head, under BC it reaches the backbone's
LoRA adapters, and the FAST and VQA losses reach them. Then `train.py +experiment=cotrain|cotrain_ki`
for 3 steps (in-process, as tests/test_train.py runs every experiment), the tokenizer in the
checkpoint and the export, the diagnostic on the KI checkpoint, and bad VQA corpora failing first.
"""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch

from test_train import composed, read_scalars, small  # noqa: E402  (same in-process runner as every experiment)

from anchoralign.data.schema import Batch
from anchoralign.training.run import main as run_main

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- gradients

def _policy(insulate: bool, action_tokens: int = 0):
    from anchoralign.models.backbones.factory import tiny_vlm
    from anchoralign.models.heads import BridgeAttentionHead
    from anchoralign.models.policy import VLAPolicy

    torch.manual_seed(0)
    bb = tiny_vlm(pretrained=False, lora={"enabled": True, "r": 4, "alpha": 8}, seed=0)
    return VLAPolicy(bb, partial(BridgeAttentionHead, chunk_size=8, hidden_dim=32), num_action_queries=4,
                     finetune="lora", insulate_action_head=insulate, action_tokens=action_tokens)


def _batch(B: int = 3) -> Batch:
    g = torch.Generator().manual_seed(1)
    a = (torch.rand(B, 8, 7, generator=g) * 2 - 1).cumsum(1).clamp(-1, 1) * 0.5  # smooth-ish chunks
    a[..., -1] = (a[..., -1] > 0).float()
    return Batch(images=torch.rand(B, 2, 3, 64, 64, generator=g), instructions=["pick the red mug and place it on the plate"] * B,
                 proprio=torch.randn(B, 8, generator=g), actions=a, action_is_pad=torch.zeros(B, 8, dtype=torch.bool),
                 episode_index=torch.zeros(B, dtype=torch.long), frame_index=torch.arange(B))


def _lora_grad_norm(policy) -> float:
    # LoRA B starts at 0, so at init only the B matrices can receive a gradient (dA = B^T ... = 0)
    gs = [p.grad for n, p in policy.backbone.named_parameters() if "lora_B" in n and p.grad is not None]
    return float(torch.stack([g.norm() for g in gs]).norm()) if gs else 0.0


def _backbone_grad_norm(policy) -> float:
    gs = [p.grad.norm() for p in policy.backbone.parameters() if p.grad is not None]
    return float(torch.stack(gs).norm()) if gs else 0.0


def test_action_gradient_reaches_the_backbone_under_bc_but_not_under_ki():
    batch = _batch()
    bc = _policy(insulate=False)
    bc(batch).action.loss.backward()
    assert _lora_grad_norm(bc) > 1e-6
    assert bc.action_queries.grad is not None and float(bc.action_queries.grad.norm()) > 0

    ki = _policy(insulate=True, action_tokens=128)
    out = ki(batch)
    out.action.loss.backward()
    assert _backbone_grad_norm(ki) == 0.0  # nothing in the backbone, adapters included
    assert ki.action_queries.grad is None  # the queries sit upstream of the stop-gradient too
    head = [p.grad.norm() for p in ki.action_head.parameters() if p.grad is not None]
    assert head and float(torch.stack(head).norm()) > 1e-6  # the head itself trains
    # the insulated head sees the same numbers as an attached one (only the gradient differs)
    ki_same = _policy(insulate=False, action_tokens=128)
    assert torch.allclose(ki_same(batch).action.loss, out.action.loss)


def test_fast_and_vqa_losses_reach_the_backbone_and_fast_inputs_do_not_leak_into_the_head():
    from anchoralign.data.fast_tokenizer import FastTokenizer
    from anchoralign.objectives.action_tokens import action_token_loss, token_targets

    batch = _batch()
    ki = _policy(insulate=True, action_tokens=128)
    tok = FastTokenizer.fit(batch.actions.numpy(), vocab_size=128)
    t = token_targets(tok.encode_batch(batch.actions.numpy()), ki.action_token_rows.lm_vocab, ki.backbone.end_id)
    assert int(t.targets[t.targets >= 0].max()) < ki.action_token_rows.lm_vocab + 128
    out = ki(batch, action_token_inputs=t.inputs)
    assert out.action_token_logits.shape == (3, t.inputs.shape[1] + 1, ki.action_token_rows.lm_vocab + 128)
    tl = action_token_loss(out.action_token_logits, t.targets)
    assert float(tl.loss.detach()) > 1.0  # untrained: far from a confident prediction
    tl.loss.backward()
    assert _lora_grad_norm(ki) > 1e-6
    assert float(ki.action_token_rows.rows.grad.norm()) > 0
    # causal layout: the FAST inputs after the queries change nothing the action head reads
    with torch.no_grad():
        plain = ki(batch).action.loss
    assert torch.allclose(plain, out.action.loss.detach(), atol=1e-6)

    ki.zero_grad(set_to_none=True)
    bb = ki.backbone
    loss = bb.answer_loss(batch.images, ["what colour is the mug ?"] * 3, ["red"] * 3)
    loss.backward()
    assert _lora_grad_norm(ki) > 1e-6


# ----------------------------------------------------------------------------- train.py runs

@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from anchoralign.testing.lerobot import write_synthetic_dataset

    root = tmp_path_factory.mktemp("data") / "tiny"
    write_synthetic_dataset(root, n_episodes=3, image_size=64, lengths=(10, 14), codec="h264")
    return root


@pytest.fixture(scope="module")
def vqa_corpus(tmp_path_factory):
    from anchoralign.data.vqa import collect_vqa

    out = tmp_path_factory.mktemp("vqa") / "corpus"
    collect_vqa(n_scenes=6, out=out, heldout_fraction=0.34, progress=False)
    return out


def _cotrain_args(corpus, extra=()):
    return [f"cotrain.corpus={corpus}", "cotrain.batch_size=4", *extra]


@pytest.mark.mujoco
@pytest.mark.parametrize("exp", ["cotrain", "cotrain_ki"])
def test_cotrain_experiments_run_3_steps(exp, dataset, vqa_corpus, tmp_path):
    from anchoralign.data.fast_tokenizer import FastTokenizer
    from anchoralign.models.artefact import load_policy

    cfg = composed(small(dataset, tmp_path, [f"+experiment={exp}", *_cotrain_args(vqa_corpus)]))
    m = run_main(cfg)
    assert m["global_step"] == 3
    fin = m["final"]
    assert fin["train/loss_vqa"] > 0
    expected = fin["train/loss_action"] + fin["train/loss_vqa"]
    if exp == "cotrain_ki":
        assert fin["train/loss_fast"] > 0 and fin["train/fast_tokens_per_chunk"] >= 1
        expected += fin["train/loss_fast"]
    else:
        assert "train/loss_fast" not in fin
    assert fin["train/loss"] == pytest.approx(expected, rel=1e-4)
    assert "val/loss_vqa" not in fin  # VQA joins training steps only
    assert len(read_scalars(tmp_path / "tb")["train/loss_vqa"]) == 3
    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=False)
    payload = ckpt["anchoralign"]["fast_tokenizer"]
    lp = load_policy(tmp_path / "export")
    if exp == "cotrain":
        assert payload is None and not (tmp_path / "export" / "fast_tokenizer").exists()
        return
    # the tokenizer the run trained with, from the checkpoint and from the export, encodes identically
    from_ckpt = FastTokenizer.from_dict(payload)
    from_export = lp.components["fast_tokenizer"]
    chunks = np.clip(np.random.default_rng(0).normal(0, 0.3, (5, 8, 7)), -1, 1)
    assert from_ckpt.encode_batch(chunks) == from_export.encode_batch(chunks)
    assert lp.policy.insulate_action_head and lp.policy.action_token_rows.num_tokens == cfg.fast.vocab_size
    # the rows trained: the export holds the run's values, not the initial ones
    assert not torch.allclose(lp.policy.action_token_rows.rows, _policy(True, cfg.fast.vocab_size).action_token_rows.rows)


@pytest.fixture(scope="module")
def moving_dataset(tmp_path_factory):
    """Episodes with held translations and a grasp (tests/test_analyze_cli.py's), so every axis has frames."""
    from test_analyze_cli import TASKS, _episode

    from anchoralign.data.lerobot.writer import LeRobotWriter

    root = tmp_path_factory.mktemp("moving") / "tabletop"
    rng = np.random.default_rng(0)
    cams = {"observation.images.front": (64, 64), "observation.images.wrist": (64, 64)}
    with LeRobotWriter(root, cams, fps=20, codec="h264", crf=20) as w:
        for e in range(3):
            a, s, f = _episode(rng)
            w.add_episode(TASKS[e % 4], s, a, {"observation.images.front": f, "observation.images.wrist": f[:, ::-1]})
    return root


@pytest.mark.mujoco
def test_diagnostic_runs_on_the_ki_checkpoint(moving_dataset, vqa_corpus, tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from anchoralign.analysis.run import main as analyze_main

    dataset = moving_dataset
    run_main(composed(small(dataset, tmp_path / "run", ["+experiment=cotrain_ki", *_cotrain_args(vqa_corpus)])))
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(REPO / "conf"), version_base="1.3"):
        cfg = compose("analyze", overrides=[
            "analysis=diagnostic", f"ckpt={tmp_path / 'run' / 'checkpoints' / 'last.ckpt'}", "data=lerobot",
            f"data.root={dataset}", f"+out_dir={tmp_path / 'diag'}", "analysis.max_episodes=1",
            "analysis.max_frames_per_axis=4", "analysis.language_probe=align_head"])
    res = analyze_main(cfg)
    (name, model), = res.data["models"].items()
    d = model["dataset"]["axes"]["direction"]
    assert d["frames"] > 0 and 0.0 <= d["action_accuracy"] <= 1.0 and 0.0 <= d["alignment"] <= 1.0


# ----------------------------------------------------------------------------- bad VQA input

def _llava(tmp_path: Path, records) -> Path:
    f = tmp_path / "llava.json"
    f.write_text(json.dumps(records))
    return f


def _png(path: Path, colour) -> Path:
    from PIL import Image

    Image.new("RGB", (32, 24), colour).save(path)
    return path


def test_llava_corpus_fills_every_camera_slot(tmp_path):
    from anchoralign.data.vqa_cotrain import CotrainVQASource

    _png(tmp_path / "a.png", (255, 0, 0))
    _png(tmp_path / "b.png", (0, 0, 255))
    f = _llava(tmp_path, [
        {"image": "a.png", "conversations": [{"from": "human", "value": "<image>\nwhat colour is it ?"},
                                             {"from": "gpt", "value": "red"},
                                             {"from": "human", "value": "is it a mug ?"}, {"from": "gpt", "value": "no"}]},
        {"image": str(tmp_path / "b.png"), "conversations": [{"from": "human", "value": "what colour ?"},
                                                             {"from": "gpt", "value": "blue"}]}])
    src = CotrainVQASource(f, num_cameras=2, image_size=64)
    assert len(src) == 3 and src.format == "llava"
    b = src.batch([0, 2])
    assert b.questions == ["what colour is it ?", "what colour ?"] and b.answers == ["red", "blue"]
    assert b.images.shape == (2, 2, 3, 64, 64)
    assert torch.equal(b.images[:, 0], b.images[:, 1])
    assert float(b.images[0, 0, 0].mean()) == pytest.approx(1.0) and float(b.images[1, 0, 2].mean()) == pytest.approx(1.0)


@pytest.mark.mujoco
@pytest.mark.parametrize("case", ["missing", "empty", "bad_image", "heldout"])
def test_bad_vqa_corpus_fails_before_training_naming_the_file(case, dataset, vqa_corpus, tmp_path):
    if case == "missing":
        corpus, match, extra = tmp_path / "nope.json", "nope.json does not exist", []
    elif case == "empty":
        corpus, match, extra = _llava(tmp_path, []), "llava.json .*has no \\(question, answer\\) items", []
    elif case == "bad_image":
        (tmp_path / "broken.jpg").write_bytes(b"not a jpeg")
        corpus = _llava(tmp_path, [{"image": "broken.jpg", "conversations": [
            {"from": "human", "value": "q ?"}, {"from": "gpt", "value": "a"}]}])
        match, extra = "llava.json: record 0: image .*broken.jpg does not open", []
    else:
        corpus, match, extra = vqa_corpus, "only the corpus's 'train' split", ["cotrain.split=heldout"]
    cfg = composed(small(dataset, tmp_path / "run", ["+experiment=cotrain", *_cotrain_args(corpus, extra)]))
    with pytest.raises((FileNotFoundError, ValueError), match=match):
        run_main(cfg)
    assert not (tmp_path / "run" / "checkpoints").exists()


@pytest.mark.parametrize("overrides,match", [
    (["+objective.lambda_vqa=1.0"], "no `cotrain` node"),
    (["+objective.lambda_fast=1.0"], "needs a `fast` node"),
    (["+experiment=cotrain_ki", "policy.action_tokens=64"], "action_tokens=64, fast.vocab_size=256"),
    (["+experiment=cotrain", "policy.finetune=frozen", "backbone.lora.enabled=false"], "VQA co-training would train nothing"),
])
def test_cotrain_config_errors_come_before_any_data(overrides, match, tmp_path):
    from anchoralign.training.run import ConfigError

    cfg = composed(small("/nonexistent/data", tmp_path, overrides))
    with pytest.raises(ConfigError, match=match):
        run_main(cfg)


@pytest.mark.mujoco
@pytest.mark.subprocess
@pytest.mark.slow  # a train.py subprocess: ~50 s on the shared 2-core box (the in-process runs above are the quick tier)
def test_cli_train_py_cotrain_ki_3_steps(vqa_corpus, tmp_path):
    """The real entry point, as a user types it: python train.py +experiment=cotrain_ki trainer.max_steps=3."""
    from _runs import metrics, run, tiny_train_args
    from anchoralign.testing.lerobot import write_synthetic_dataset

    data = tmp_path / "ds"
    write_synthetic_dataset(data, n_episodes=3, image_size=64, lengths=(10, 14), codec="h264")
    out = tmp_path / "run"
    args = [a for a in tiny_train_args(data, steps=3) if not a.startswith("callbacks.model_checkpoint")]
    run([REPO / "train.py", "+experiment=cotrain_ki", *args, "policy.num_action_queries=4",
         f"cotrain.corpus={vqa_corpus}", "cotrain.batch_size=2", f"hydra.run.dir={out}"])
    m = metrics(out)
    assert m["global_step"] == 3 and m["experiment"] == ["cotrain_ki"]
    assert (out / "export" / "fast_tokenizer" / "bpe_tokenizer.json").is_file()
