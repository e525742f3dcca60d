"""Native Qwen2.5-VL (StarVLA's backbone) at a tiny configuration: same interface, masks, M-RoPE positions."""

import pytest
import torch

from anchoralign.models.backbones.base import BackboneOutput
from anchoralign.models.backbones.lora import LoraSettings, apply_lora
from anchoralign.models.backbones.qwen_vl import QwenVLBackbone

INSTR = ["pick up the red mug", "pick up the pink ball and place it on the white plate"]


@pytest.fixture(scope="module")
def model():
    return QwenVLBackbone.tiny(seed=0).eval()


def _imgs(b=2):
    return torch.rand(b, 2, 3, 64, 64, generator=torch.Generator().manual_seed(0))


def test_forward_masks_and_positions(model):
    q = 5
    out = model(_imgs(), INSTR, torch.randn(2, q, model.hidden_size))
    assert isinstance(out, BackboneOutput)
    assert len(out.hidden_states) == model.num_layers == 2
    b, t, d = out.final_hidden.shape
    assert all(h.shape == (b, t, d) for h in out.hidden_states)
    # 64x64 -> 56x56 -> 4x4 patches of 14 -> 2x2 merge -> 4 visual tokens per image, two cameras
    assert out.vision_mask.sum(1).tolist() == [8, 8]
    assert torch.equal(out.vision_mask.long() + out.text_mask.long() + out.appended_mask.long(), out.attention_mask)
    assert out.appended_mask[:, -q:].all() and out.num_appended == q
    assert (out.last_text_index == t - q - 1).all() and out.text_mask[:, t - q - 1].all()
    ids = model.tokenizer.convert_tokens_to_ids("<|image_pad|>")
    assert model.model.config.image_token_id == ids
    # M-RoPE: [3, B, T]; appended positions continue one step each after the prompt's largest position
    assert out.position_ids.shape == (3, b, t)
    prompt_max = out.position_ids[:, :, : t - q].amax(dim=(0, 2))
    for i in range(b):
        assert out.position_ids[:, i, t - q :].tolist() == [list(range(int(prompt_max[i]) + 1, int(prompt_max[i]) + 1 + q))] * 3
    # vision tokens use 2-D positions: height/width axes differ within an image
    vis = out.vision_mask[0]
    assert not torch.equal(out.position_ids[1, 0][vis], out.position_ids[2, 0][vis])
    assert out.attention_mask[0, 0] == 0  # the shorter instruction is left-padded


def test_decoder_only_path_and_backward(model):
    imgs = _imgs()
    q = torch.randn(2, 3, model.hidden_size, requires_grad=True)
    model.train()
    try:
        out = model(imgs, INSTR, q)
        states = model.decoder_hidden_states(out.inputs_embeds, out.attention_mask, out.position_ids)
        assert all(torch.equal(a, b) for a, b in zip(states, out.hidden_states))
        p = out.prefix_len
        pre = model.decoder_hidden_states(out.inputs_embeds[:, :p], out.attention_mask[:, :p], out.position_ids[..., :p])
        torch.testing.assert_close(pre[-1], out.hidden_states[-1][:, :p], atol=2e-5, rtol=1e-4)
        model.zero_grad()
        sum(h[out.appended_mask].pow(2).mean() for h in out.hidden_states).backward()
    finally:
        model.eval()
    assert q.grad.abs().sum() > 0
    vis_grad = model.model.model.visual.blocks[0].attn.qkv.weight.grad
    assert vis_grad is not None and vis_grad.abs().sum() > 0
    model.zero_grad()


def test_language_paths(model):
    imgs = _imgs()
    loss = model.answer_loss(imgs, ["what colour is the mug ?", "how many objects are on the table ?"], ["red", "two"])
    assert torch.isfinite(loss) and loss > 0
    preds = model.generate(imgs, ["what colour is the mug ?", "is there a red mug ?"], max_new_tokens=3)
    assert len(preds) == 2 and all(isinstance(p, str) for p in preds)
    assert model.tokenizer.convert_ids_to_tokens(model.token_id("up")) == "up"
    assert model.lm_head.weight.shape[0] == len(model.tokenizer)


def test_adapters_disabled_equals_base():
    base = QwenVLBackbone.tiny(seed=1).eval()
    lora = QwenVLBackbone.tiny(seed=1).eval()
    apply_lora(lora, LoraSettings(enabled=True, r=4, alpha=8))
    with torch.no_grad():
        for n, p in lora.named_parameters():
            if "lora_B" in n:
                p.normal_(0, 0.05)
    assert not any("lm_head" in n for n, p in lora.named_parameters() if "lora_" in n)
    imgs = _imgs()
    ref = base(imgs, INSTR)
    assert (lora(imgs, INSTR).final_hidden - ref.final_hidden).abs().max() > 1e-3
    with lora.adapters_disabled():
        off = lora(imgs, INSTR)
    assert torch.equal(off.final_hidden, ref.final_hidden)
    assert all(torch.equal(a, b) for a, b in zip(off.hidden_states, ref.hidden_states))


def test_bad_inputs(model, tmp_path):
    with pytest.raises(ValueError, match=r"got 3 images per sample .* num_cameras=2"):
        model(torch.rand(2, 3, 3, 64, 64), INSTR)
    with pytest.raises(ValueError, match="appended_embeds must be"):
        model(_imgs(), INSTR, torch.randn(2, 3, 5))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        QwenVLBackbone.from_pretrained(tmp_path / "no-qwen")
