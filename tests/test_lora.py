"""LoRA through peft: all linear layers but the LM head, the anchor with adapters disabled, merge/export."""

import pytest
import torch
from peft.tuners.tuners_utils import BaseTunerLayer

from anchoralign.models.backbones.lora import (
    LoraSettings, adapters_disabled, apply_lora, has_lora, lora_state_dict, lora_target_names, merge_lora,
)
from anchoralign.models.backbones.prismatic import PrismaticBackbone
from anchoralign.models.backbones.tiny import build_tiny_vlm

INSTR = ["pick up the red mug", "pick up the pink ball and place it on the plate"]


def _images():
    return torch.rand(2, 2, 3, 64, 64, generator=torch.Generator().manual_seed(0))


def _perturb_adapters(model, std=0.05):
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for n, p in model.named_parameters():
            if "lora_B" in n:
                p.copy_(torch.randn(p.shape, generator=g) * std)


@pytest.fixture()
def pair():
    base = build_tiny_vlm(seed=0).eval()
    lora = build_tiny_vlm(seed=0).eval()
    apply_lora(lora, LoraSettings(enabled=True, r=8, alpha=16))
    _perturb_adapters(lora)
    return base, lora


def test_targets_every_linear_but_the_lm_head(pair):
    base, lora = pair
    names = lora_target_names(base)
    assert "language_model.lm_head" not in names
    assert any(n.startswith("vision_backbone.featurizer.") for n in names)
    assert any(n.startswith("vision_backbone.fused_featurizer.") for n in names)
    assert {"projector.fc1", "projector.fc2", "projector.fc3"} <= set(names)
    assert "language_model.model.layers.3.mlp.down_proj" in names
    adapted = [n for n, m in lora.named_modules() if isinstance(m, BaseTunerLayer)]
    assert sorted(adapted) == sorted(names)
    trainable = [n for n, p in lora.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    assert not lora.lm_head.weight.requires_grad
    r8 = lora.get_submodule("language_model.model.layers.0.self_attn.q_proj")
    assert r8.r["default"] == 8 and r8.scaling["default"] == 2.0


def test_adapters_disabled_equals_the_base_model_exactly(pair):
    base, lora = pair
    imgs, q = _images(), torch.randn(2, 4, 128)
    ref = base(imgs, INSTR, q)
    on = lora(imgs, INSTR, q)
    assert (on.final_hidden - ref.final_hidden).abs().max() > 1e-3  # adapters do change the output
    with lora.adapters_disabled():
        off = lora(imgs, INSTR, q)
        dec = lora.decoder_hidden_states(on.inputs_embeds, on.attention_mask, on.position_ids)
        ref_dec = base.decoder_hidden_states(on.inputs_embeds, on.attention_mask, on.position_ids)
    assert torch.equal(off.final_hidden, ref.final_hidden)
    assert all(torch.equal(a, b) for a, b in zip(off.hidden_states, ref.hidden_states))
    assert all(torch.equal(a, b) for a, b in zip(dec, ref_dec))
    # leaving the context restores adapters and what trains
    again = lora(imgs, INSTR, q)
    assert torch.equal(again.final_hidden, on.final_hidden)
    assert all(p.requires_grad for n, p in lora.named_parameters() if "lora_" in n)


def test_teacher_pass_under_no_grad_then_student_backward(pair):
    _, lora = pair
    lora.train()
    imgs = _images()
    out = lora(imgs, INSTR)
    with torch.no_grad(), adapters_disabled(lora):
        teacher = lora.decoder_hidden_states(out.inputs_embeds, out.attention_mask, out.position_ids)
    loss = sum((s - t).pow(2).mean() for s, t in zip(out.hidden_states, teacher))
    loss.backward()
    grads = [p.grad for n, p in lora.named_parameters() if "lora_" in n]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0


def test_merge_folds_adapters_and_exports(pair, tmp_path):
    _, lora = pair
    imgs = _images()
    before = lora(imgs, INSTR).final_hidden
    n_adapted = sum(isinstance(m, BaseTunerLayer) for m in lora.modules())
    assert len(lora_state_dict(lora)) == 2 * n_adapted  # one A and one B per adapted layer
    with pytest.raises(ValueError, match="merge_lora"):
        lora.save_pretrained(tmp_path / "x")
    merge_lora(lora)
    assert not has_lora(lora)
    after = lora(imgs, INSTR).final_hidden
    torch.testing.assert_close(after, before, atol=1e-4, rtol=1e-4)
    lora.save_pretrained(tmp_path / "merged")
    back = PrismaticBackbone.from_pretrained(tmp_path / "merged")
    assert torch.equal(back(imgs, INSTR).final_hidden, after)


def test_bad_settings():
    m = build_tiny_vlm(seed=0)
    with pytest.raises(ValueError, match="rank must be positive"):
        apply_lora(m, LoraSettings(enabled=True, r=0))
    apply_lora(m, LoraSettings(enabled=True, r=4, alpha=8))
    with pytest.raises(ValueError, match="already has LoRA"):
        apply_lora(m, LoraSettings(enabled=True, r=4))


def test_decoder_scope_adapts_the_decoder_only_and_the_towers_run_once_per_step():
    """lora.scope=decoder: towers and projector stay pretrained and frozen, so the anchor teacher
    (teacher_towers) gets the student's own vision tokens and the towers run once per step."""
    from anchoralign.objectives.anchor import AnchorTeacher

    bb = build_tiny_vlm(seed=0)
    apply_lora(bb, LoraSettings(enabled=True, r=4, alpha=8, scope="decoder"))
    adapted = [n for n, m in bb.named_modules() if isinstance(m, BaseTunerLayer)]
    assert adapted and all(n.startswith("language_model.model.") for n in adapted)
    assert not any(p.requires_grad for p in bb.vision_backbone.parameters())
    assert not any(p.requires_grad for p in bb.projector.parameters())
    all_scope = build_tiny_vlm(seed=0)
    apply_lora(all_scope, LoraSettings(enabled=True, r=4, alpha=8))
    assert len(adapted) < sum(isinstance(m, BaseTunerLayer) for m in all_scope.modules())
    _perturb_adapters(bb)
    calls = []
    bb.vision_backbone.register_forward_hook(lambda *a: calls.append(1))
    imgs, q = torch.rand(2, 2, 3, 64, 64), torch.randn(2, 3, bb.hidden_size)
    student = bb(imgs, INSTR, q)
    teacher = AnchorTeacher(bb, "adapters_disabled", "teacher_towers").hidden_states(student, imgs, INSTR)
    assert len(calls) == 1
    with bb.adapters_disabled():  # what the teacher computes without the reuse
        ref = bb(imgs.clone(), INSTR)
    assert len(calls) == 2
    for a, b in zip(teacher, ref.hidden_states):
        torch.testing.assert_close(a, b)
    assert (student.hidden_states[-1][:, : ref.prefix_len] - ref.hidden_states[-1]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="lora.scope must be one of"):
        LoraSettings(scope="towers")
