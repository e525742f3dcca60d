"""Prismatic-layout checkpoints: written by a test, loaded back, same outputs; clear errors otherwise."""

import json

import pytest
import torch

from anchoralign.models.backbones.prismatic_checkpoint import (
    config_from_prismatic_json, load_prismatic_checkpoint, save_prismatic_checkpoint,
)
from anchoralign.models.backbones.tiny import build_tiny_vlm

INSTR = ["pick up the red mug", "pick up the pink ball and place it on the plate"]


@pytest.fixture(scope="module")
def model():
    return build_tiny_vlm(seed=5).eval()


@pytest.fixture()
def run_dir(model, tmp_path):
    return save_prismatic_checkpoint(model, tmp_path / "prism-tiny")


def _imgs():
    return torch.rand(2, 2, 3, 64, 64, generator=torch.Generator().manual_seed(2))


def test_written_layout_is_prismatics(run_dir):
    ckpts = list((run_dir / "checkpoints").glob("*.pt"))
    assert len(ckpts) == 1
    groups = torch.load(ckpts[0], map_location="cpu", weights_only=True)["model"]
    assert set(groups) == {"projector", "llm_backbone", "vision_backbone"}
    assert {"projector.0.weight", "projector.2.weight", "projector.4.bias"} <= set(groups["projector"])
    assert "llm.model.layers.0.self_attn.q_proj.weight" in groups["llm_backbone"]
    assert any(k.startswith("dino_featurizer.") for k in groups["vision_backbone"])
    assert any(k.startswith("siglip_featurizer.") for k in groups["vision_backbone"])
    cfg = json.loads((run_dir / "config.json").read_text())
    assert cfg["model"]["arch_specifier"].endswith("fused-gelu-mlp")


def test_load_reproduces_outputs(model, run_dir):
    back = load_prismatic_checkpoint(run_dir)
    imgs, q = _imgs(), torch.randn(2, 4, model.hidden_size)
    a, b = model(imgs, INSTR, q), back(imgs, INSTR, q)
    assert torch.equal(a.final_hidden, b.final_hidden)
    assert all(torch.equal(x, y) for x, y in zip(a.hidden_states, b.hidden_states))


def test_vision_towers_from_hf_parts(model, tmp_path):
    run = save_prismatic_checkpoint(model, tmp_path / "novision", include_vision=False)
    groups = torch.load(next((run / "checkpoints").glob("*.pt")), weights_only=True)["model"]
    assert "vision_backbone" not in groups
    with pytest.raises(ValueError, match="no vision_backbone weights; pass vision_parts"):
        load_prismatic_checkpoint(run)
    model.vision_backbone.featurizer.save_pretrained(tmp_path / "dino")
    model.vision_backbone.fused_featurizer.save_pretrained(tmp_path / "siglip")
    back = load_prismatic_checkpoint(run, vision_parts={"dino": tmp_path / "dino", "siglip": tmp_path / "siglip"})
    imgs = _imgs()
    assert torch.equal(back(imgs, INSTR).final_hidden, model(imgs, INSTR).final_hidden)
    with pytest.raises(FileNotFoundError, match="vision part 'dino'"):
        load_prismatic_checkpoint(run, vision_parts={"dino": tmp_path / "nope", "siglip": tmp_path / "siglip"})


def test_missing_path_and_files(run_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_prismatic_checkpoint(tmp_path / "no-such-run")
    for f in (run_dir / "checkpoints").glob("*.pt"):
        f.unlink()
    with pytest.raises(FileNotFoundError, match=r"no checkpoints/\*\.pt"):
        load_prismatic_checkpoint(run_dir)


def test_shape_mismatch_names_the_tensor(run_dir):
    cfg = json.loads((run_dir / "config.json").read_text())
    cfg["anchoralign"]["llm"]["intermediate_size"] = 256  # checkpoint was written with 384
    (run_dir / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"(?s)do not match the configuration.*mlp\.(gate|up|down)_proj\.weight: weights \(384, 128\) vs config \(256, 128\)"):
        load_prismatic_checkpoint(run_dir)


def test_timm_layout_and_foreign_checkpoints_are_refused(run_dir):
    pt = next((run_dir / "checkpoints").glob("*.pt"))
    groups = torch.load(pt, weights_only=True)["model"]
    groups["vision_backbone"] = {"dino_featurizer.blocks.0.attn.qkv.weight": torch.zeros(3, 3)}
    torch.save({"model": groups}, pt)
    with pytest.raises(ValueError, match="timm layout"):
        load_prismatic_checkpoint(run_dir)
    torch.save({"state_dict": {}}, pt)
    with pytest.raises(ValueError, match="not a Prismatic checkpoint"):
        load_prismatic_checkpoint(run_dir)


def test_release_config_maps_to_the_real_sizes():
    cfg = config_from_prismatic_json({"model": {
        "vision_backbone_id": "dinosiglip-vit-so-224px", "llm_backbone_id": "qwen25-0_5b-extra",
        "arch_specifier": "no-align+fused-gelu-mlp", "image_resize_strategy": "resize-naive"}})
    assert cfg.dino["hidden_size"] + cfg.siglip["hidden_size"] == 2176  # fused patch width
    assert cfg.llm["hidden_size"] == 896 and cfg.llm["num_hidden_layers"] == 24 and cfg.llm["num_key_value_heads"] == 2
    assert cfg.dino["num_register_tokens"] == 4 and cfg.vision_feature_layer == -2
    assert (cfg.image_size // cfg.dino["patch_size"]) ** 2 == 256
    with pytest.raises(ValueError, match="unknown vision backbone"):
        config_from_prismatic_json({"model": {"vision_backbone_id": "clip", "llm_backbone_id": "x"}})
