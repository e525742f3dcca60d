"""The policy artefact and its one loader: portable exports (no pretrained weights needed), no code
run from crafted checkpoints or configs, optional components, the VQA benchmark on a policy."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from anchoralign.models import artefact
from anchoralign.models.artefact import PolicyLoadError, load_policy
from anchoralign.models.policy import build_policy
from anchoralign.models.rollout import VLARolloutPolicy, load_rollout_policy
from anchoralign.training.export import export_policy

sys.path.insert(0, str(Path(__file__).parent))
from _policy_inputs import Obs, stats  # noqa: E402
from _runs import REPO, env  # noqa: E402

LORA = {"enabled": True, "r": 4, "alpha": 8}
HEAD = {"_target_": "anchoralign.models.heads.BridgeAttentionHead", "_partial_": True, "chunk_size": 8, "num_heads": 4}
META = {"cameras": ["front", "wrist"], "image_size": 64, "crop_area": 0.9}


def _tiny_folder(path: Path) -> dict:
    from anchoralign.models.backbones.tiny import build_tiny_vlm

    build_tiny_vlm(seed=3).save_pretrained(path)
    return {"_target_": "anchoralign.models.backbones.factory.tiny_vlm", "path": str(path), "lora": LORA}


def _prismatic_folder(path: Path) -> dict:
    from anchoralign.models.backbones.prismatic_checkpoint import save_prismatic_checkpoint
    from anchoralign.models.backbones.tiny import build_tiny_vlm

    bb = build_tiny_vlm(seed=4)
    save_prismatic_checkpoint(bb, path)
    bb.tokenizer.save_pretrained(str(path / "tokenizer"))
    return {"_target_": "anchoralign.models.backbones.factory.prismatic_qwen25", "path": str(path), "dtype": "float32",
            "lora": LORA}


def _qwen_folder(path: Path) -> dict:
    from anchoralign.models.backbones.qwen_vl import QwenVLBackbone

    bb = QwenVLBackbone.tiny(seed=5)
    bb.model.save_pretrained(str(path))
    bb.tokenizer.save_pretrained(str(path))
    bb.image_processor.save_pretrained(str(path))
    return {"_target_": "anchoralign.models.backbones.factory.qwen25_vl", "name_or_path": str(path),
            "dtype": "float32", "image_pixels": 56 * 56, "lora": LORA}


BACKBONES = {"tiny_vlm": _tiny_folder, "prismatic_qwen25": _prismatic_folder, "qwen25_vl": _qwen_folder}

_FRESH = """
import json, sys
import numpy as np
sys.path.insert(0, {tests!r})
from _policy_inputs import Obs
from anchoralign.models.rollout import load_rollout_policy
out = {{}}
for name, path in json.loads(sys.argv[1]).items():
    ro = load_rollout_policy(path)
    chunk, word = ro.act_and_diagnose(Obs(7))
    out[name] = {{"chunk": chunk.tolist(), "word": word}}
print("RESULT" + json.dumps(out))
"""


@pytest.mark.subprocess
def test_export_loads_in_a_fresh_process_without_the_pretrained_weights(tmp_path):
    """Each backbone family is built from its pretrained folder, exported, the folder deleted; a new
    process (no pretrained weights anywhere) loads the export and acts exactly as the original."""
    exports, expected = {}, {}
    for name, make in BACKBONES.items():
        torch.manual_seed(0)
        cfg = {"backbone": make(tmp_path / "pretrained" / name), "action_head": HEAD,
               "policy": {"num_action_queries": 8, "finetune": "lora"}}
        policy = build_policy(OmegaConf.create(cfg)).eval()
        with torch.no_grad():  # move the adapters off zero so a lost LoRA weight would show
            for n, p in policy.named_parameters():
                if "lora_B" in n:
                    p.normal_(0, 0.05)
        ro = VLARolloutPolicy(policy, stats(), META)
        chunk, word = ro.act_and_diagnose(Obs(7))
        assert np.array_equal(chunk, ro.act_chunk(Obs(7))) and word == ro.diagnose(Obs(7))
        expected[name] = (chunk, word)
        exports[name] = str(export_policy(policy, tmp_path / "exports" / name, cfg, stats(), META))
        spec = json.loads((Path(exports[name]) / "policy.json").read_text())
        assert spec["backbone"]["family"] == ("qwen25_vl" if name == "qwen25_vl" else "prismatic")
        assert spec["backbone"]["lora"]["r"] == 4
    shutil.rmtree(tmp_path / "pretrained")
    r = subprocess.run([sys.executable, "-c", _FRESH.format(tests=str(Path(__file__).parent)), json.dumps(exports)],
                       cwd=tmp_path, env={**env(), "HF_HUB_OFFLINE": "1"}, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    got = json.loads(r.stdout.split("RESULT", 1)[1])
    for name, (chunk, word) in expected.items():
        np.testing.assert_allclose(np.asarray(got[name]["chunk"], np.float32), chunk, atol=1e-6, err_msg=name)
        assert got[name]["word"] == word, name


@pytest.fixture(scope="module")
def tiny_export(tmp_path_factory):
    cfg = {"backbone": {"_target_": "anchoralign.models.backbones.factory.tiny_vlm", "pretrained": False, "lora": LORA},
           "action_head": HEAD, "policy": {"num_action_queries": 8, "finetune": "lora"}}
    torch.manual_seed(0)
    policy = build_policy(OmegaConf.create(cfg)).eval()
    out = tmp_path_factory.mktemp("export") / "export"
    export_policy(policy, out, cfg, stats(), META)
    return out, policy, cfg


def test_checkpoint_key_is_the_modules():
    from anchoralign.training.module import CKPT_KEY

    assert artefact.CKPT_KEY == CKPT_KEY


class _Payload:
    """Unpickling this runs `Path.touch(marker)`: what a malicious checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_crafted_checkpoint_does_not_run(tiny_export, tmp_path):
    from anchoralign.analysis.loading import read_run_config
    from anchoralign.analysis.vqa_retention import run_checkpoints

    marker = tmp_path / "pwned"
    evil = {"state_dict": {}, "global_step": 3, "anchoralign": {"config": {}, "norm_stats": _Payload(marker)}}
    torch.save(evil, tmp_path / "evil.ckpt")
    pickle.loads(pickle.dumps(_Payload(marker)))  # the payload is live: plain unpickling runs it
    assert marker.exists()
    marker.unlink()
    for load in (load_policy, load_rollout_policy, read_run_config, run_checkpoints):
        with pytest.raises(PolicyLoadError, match="weights-only allowlist"):
            load(tmp_path / "evil.ckpt")
        assert not marker.exists(), load.__name__


def test_crafted_configs_name_nothing_to_import(tiny_export, tmp_path):
    src, _, cfg = tiny_export
    bad = tmp_path / "bad_head"
    shutil.copytree(src, bad)
    spec = json.loads((bad / "policy.json").read_text())
    spec["head"]["name"] = "os.system"
    (bad / "policy.json").write_text(json.dumps(spec))
    with pytest.raises(PolicyLoadError, match="action head 'os.system' is not one this package builds"):
        load_policy(bad)
    spec["head"]["name"] = "bridge_attention"
    spec["backbone"]["family"] = "builtins.eval"
    (bad / "policy.json").write_text(json.dumps(spec))
    with pytest.raises(PolicyLoadError, match="family 'builtins.eval' is not one this package can rebuild"):
        load_policy(bad)
    # a checkpoint (weights-only) whose config names a callable as its backbone builder
    marker = tmp_path / "pwned"
    ckpt = {"state_dict": {}, "anchoralign": {"norm_stats": stats().to_dict(), "action_dim": 7, "config": {
        "backbone": {"_target_": "pathlib.Path.touch", "self": str(marker)}, "action_head": HEAD}}}
    torch.save(ckpt, tmp_path / "target.ckpt")
    with pytest.raises(PolicyLoadError, match=r"backbone._target_='pathlib.Path.touch' is not a builder"):
        load_policy(tmp_path / "target.ckpt")
    assert not marker.exists()


def test_export_layout_and_errors(tiny_export, tmp_path):
    src, policy, _ = tiny_export
    assert sorted(p.name for p in src.iterdir()) == ["backbone", "config.yaml", "model.safetensors", "norm_stats.json",
                                                     "policy.json", "processor.json"]
    assert load_policy(src.parent).source == str(src)  # a run directory: its export/
    lp = load_policy(src)
    assert lp.kind == "export" and lp.processor.cameras == ["front", "wrist"] and lp.processor.crop_area == 0.9
    assert lp.processor.chunk_size == 8 and lp.spec.head.name == "bridge_attention"
    for (k, v), (k2, v2) in zip(policy.state_dict().items(), lp.policy.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    half = tmp_path / "half"
    shutil.copytree(src, half)
    (half / "processor.json").unlink()
    with pytest.raises(PolicyLoadError, match=r"lacks \['processor.json'\]"):
        load_policy(half)
    (half / "processor.json").write_text((src / "processor.json").read_text())
    shutil.rmtree(half / "backbone")
    with pytest.raises(PolicyLoadError, match="cannot rebuild the backbone.*tokenizer"):
        load_policy(half)
    with pytest.raises(ValueError, match="without normalisation stats"):
        export_policy(policy, tmp_path / "x", {"action_head": HEAD}, None)
    with pytest.raises(ValueError, match="does not describe this policy"):
        export_policy(policy, tmp_path / "x", {"action_head": HEAD, "policy": {"num_action_queries": 4}}, stats(), META)


class _Vocab:
    """A registered component: a word list saved as JSON."""

    def __init__(self, words):
        self.words = list(words)

    def save(self, folder):
        Path(folder).mkdir(parents=True, exist_ok=True)
        (Path(folder) / "words.json").write_text(json.dumps(self.words))

    @classmethod
    def load(cls, folder):
        return cls(json.loads((Path(folder) / "words.json").read_text()))


def test_components_are_saved_and_loaded_through_the_hook(tiny_export, tmp_path, monkeypatch):
    _, policy, cfg = tiny_export
    with pytest.raises(ValueError, match="not registered"):
        export_policy(policy, tmp_path / "e", cfg, stats(), META, components={"vocab": _Vocab(["up"])})
    monkeypatch.setitem(artefact.COMPONENTS, "vocab", _Vocab)
    out = export_policy(policy, tmp_path / "e", cfg, stats(), META, components={"vocab": _Vocab(["up", "down"])})
    assert json.loads((out / "policy.json").read_text())["components"] == ["vocab"]
    assert load_policy(out).components["vocab"].words == ["up", "down"]
    monkeypatch.delitem(artefact.COMPONENTS, "vocab")
    with pytest.raises(PolicyLoadError, match="component 'vocab', which this install does not know"):
        load_policy(out)


def test_fast_tokenizer_component_roundtrip(tiny_export, tmp_path):
    fast = pytest.importorskip("anchoralign.data.fast_tokenizer")
    _, policy, cfg = tiny_export
    rng = np.random.default_rng(0)
    chunks = np.clip(rng.normal(0, 0.3, (64, 8, 7)), -1, 1)
    tok = fast.FastTokenizer.fit(chunks, vocab_size=256)
    out = export_policy(policy, tmp_path / "e", cfg, stats(), META, components={"fast_tokenizer": tok})
    back = load_policy(out).components["fast_tokenizer"]
    assert back.encode(chunks[0]) == tok.encode(chunks[0])


def test_legacy_export_and_checkpoint_load_through_the_same_loader(tiny_export, tmp_path):
    """A previous-layout export and a .ckpt give the same actions as the portable export."""
    from anchoralign.training.module import AnchorAlignModule, ObjectiveConfig, OptimConfig
    from safetensors.torch import save_model

    src, policy, cfg = tiny_export
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    save_model(policy, str(legacy / "model.safetensors"))
    OmegaConf.save(OmegaConf.create(cfg), legacy / "config.yaml")
    stats().save(legacy / "norm_stats.json")
    (legacy / "meta.json").write_text(json.dumps({"chunk_size": 8, "action_dim": 7, **META}))
    module = AnchorAlignModule(policy, ObjectiveConfig(), OptimConfig(), norm_stats=stats(), config=cfg, meta=META)
    ckpt = {"state_dict": module.state_dict(), "global_step": 5}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, tmp_path / "last.ckpt")
    ref = load_rollout_policy(src).act_chunk(Obs(2))
    for path, kind in ((legacy, "legacy_export"), (tmp_path / "last.ckpt", "checkpoint")):
        assert load_policy(path).kind == kind
        np.testing.assert_array_equal(load_rollout_policy(path).act_chunk(Obs(2)), ref)
    assert load_policy(tmp_path / "last.ckpt").global_step == 5


def test_vqa_benchmark_on_a_policy_export_and_checkpoint(tiny_export, tmp_path):
    """`eval.py benchmark=vqa ckpt=<policy>` scores the policy's finetuned VLM (issue 16 item 3)."""
    from anchoralign.evaluation.vqa import load_backbone_for_vqa

    src, policy, _ = tiny_export
    bb, name = load_backbone_for_vqa(str(src))
    assert name == str(src) and bb.__class__.__name__ == "PrismaticBackbone"
    imgs = torch.rand(1, 2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    assert torch.equal(bb(imgs, ["what color is the mug ?"]).final_hidden,
                       policy.backbone(imgs, ["what color is the mug ?"]).final_hidden)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="not a backbone folder .* nor a policy"):
        load_backbone_for_vqa(str(tmp_path / "empty"))
