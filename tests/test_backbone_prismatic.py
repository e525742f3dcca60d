"""The Prismatic-style composite at its tiny configuration: layout, masks, states, gradients, errors."""

import pytest
import torch

from anchoralign.models.backbones.base import BackboneOutput
from anchoralign.models.backbones.prismatic import PrismaticBackbone
from anchoralign.models.backbones.tiny import build_tiny_vlm

INSTR = ["pick up the red mug and place it on the plate", "pick up the cyan ball"]


@pytest.fixture(scope="module")
def model():
    return build_tiny_vlm(seed=0).eval()


def _images(b=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 2, 3, 64, 64, generator=g)


def test_forward_layout_and_masks(model):
    q = 8
    out = model(_images(), INSTR, torch.randn(2, q, model.hidden_size))
    assert isinstance(out, BackboneOutput)
    assert len(out.hidden_states) == model.num_layers == 4
    b, t, d = out.final_hidden.shape
    assert (b, d) == (2, 128) and all(h.shape == (b, t, d) for h in out.hidden_states)
    nv = model.num_vision_tokens
    assert nv == 2 * 64
    assert out.vision_mask.sum(1).tolist() == [nv, nv]
    assert out.appended_mask.sum(1).tolist() == [q, q] and out.appended_mask[:, -q:].all()
    assert out.num_appended == q and out.prefix_len == t - q
    # masks are disjoint and cover exactly the attended positions
    total = out.vision_mask.long() + out.text_mask.long() + out.appended_mask.long()
    assert torch.equal(total, out.attention_mask)
    for i, s in enumerate(INSTR):
        n_prompt = len(model.tokenizer(model.prompt.action_prompt(s), add_special_tokens=False)["input_ids"])
        assert out.text_mask[i].sum() == n_prompt
        first = int(out.attention_mask[i].argmax())  # left padding: first real position
        assert out.text_mask[i, first] and out.vision_mask[i, first + 1 : first + 1 + nv].all()  # patches after tok0
        assert out.last_text_index[i] == t - q - 1 and out.text_mask[i, t - q - 1]
        assert out.position_ids[i, first] == 0 and out.position_ids[i, -1] == out.attention_mask[i].sum() - 1
    # the sample with the shorter prompt is left-padded
    assert out.attention_mask[1, 0] == 0 and out.attention_mask[0].all()


def test_prompt_layout_is_vla_adapter_question(model):
    p = model.prompt.action_prompt("Pick up the Red Mug.")
    assert p == "<|im_start|> user What action should the robot take to pick up the red mug? <|im_end|> <|im_start|> assistant"
    ids = model.tokenizer(p, add_special_tokens=False)["input_ids"]
    assert model.tokenizer.unk_token_id not in ids


def test_left_padding_does_not_change_a_sample(model):
    imgs = _images()
    q = torch.randn(2, 4, model.hidden_size)
    both = model(imgs, INSTR, q)
    alone = model(imgs[1:], INSTR[1:], q[1:])
    m = both.attention_mask[1].bool()
    for hb, ha in zip(both.hidden_states, alone.hidden_states):
        torch.testing.assert_close(hb[1][m], ha[0], atol=2e-5, rtol=1e-4)


def test_decoder_only_path_reproduces_forward_and_prefix(model):
    out = model(_images(), INSTR, torch.randn(2, 6, model.hidden_size))
    states = model.decoder_hidden_states(out.inputs_embeds, out.attention_mask, out.position_ids)
    assert all(torch.equal(a, b) for a, b in zip(states, out.hidden_states))
    p = out.prefix_len  # causal: the prefix alone gives the prefix states (what the anchor runs)
    pre = model.decoder_hidden_states(out.inputs_embeds[:, :p], out.attention_mask[:, :p], out.position_ids[..., :p])
    for a, b in zip(pre, out.hidden_states):
        torch.testing.assert_close(a, b[:, :p], atol=2e-5, rtol=1e-4)
    # the last layer is pre-norm; final_hidden is the final RMSNorm of it
    torch.testing.assert_close(model.decoder.norm(out.hidden_states[-1]), out.final_hidden)


def test_deterministic_and_backward_reaches_every_part(model):
    imgs = _images()
    q = torch.randn(2, 4, model.hidden_size, requires_grad=True)
    model.train()
    try:
        a = model(imgs, INSTR, q)
        b = model(imgs, INSTR, q)
        assert torch.equal(a.final_hidden, b.final_hidden)
        loss = sum(h[a.appended_mask].pow(2).mean() for h in a.hidden_states) + a.final_hidden[a.vision_mask].mean()
        model.zero_grad()
        loss.backward()
    finally:
        model.eval()
    for name in ("vision_backbone.featurizer.encoder.layer.0.attention.q_proj.weight",
                 "vision_backbone.fused_featurizer.encoder.layers.1.mlp.fc1.weight", "projector.fc1.weight",
                 "language_model.model.layers.0.self_attn.q_proj.weight"):
        g = model.get_parameter(name).grad
        assert g is not None and g.abs().sum() > 0, name
    assert q.grad is not None and q.grad.abs().sum() > 0
    model.zero_grad()


@pytest.fixture()
def one_thread():
    """Short training loops here run far faster on one thread when the CPU is shared."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_answer_loss_learns_and_generate_answers(one_thread):
    torch.manual_seed(0)
    m = build_tiny_vlm(seed=1)
    imgs = torch.zeros(4, 2, 3, 64, 64)  # four plainly different image sets
    for i in range(4):
        imgs[i, :, i % 3] = 1.0 if i < 3 else 0.5
    qs = ["what colour is the mug ?"] * 4
    ans = ["red", "blue", "green", "pink"]
    opt = torch.optim.AdamW(m.parameters(), lr=5e-3)
    first = None
    for _ in range(20):
        loss = m.answer_loss(imgs, qs, ans)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first
    m.eval()
    preds = m.generate(imgs, qs, max_new_tokens=4)
    assert len(preds) == 4 and all(isinstance(p, str) for p in preds)
    assert sum(p == a for p, a in zip(preds, ans)) >= 3


def test_token_id_and_lm_head(model):
    assert model.lm_head.weight.shape == (len(model.tokenizer), model.hidden_size)
    assert model.tokenizer.convert_ids_to_tokens(model.token_id("left")) == "left"
    with pytest.raises(ValueError, match="not a single known token"):
        model.token_id("to the left")
    model.freeze_lm_head()
    assert not model.lm_head.weight.requires_grad


def test_bad_inputs_name_the_problem(model):
    with pytest.raises(ValueError, match=r"got 3 images per sample .* num_cameras=2"):
        model(torch.rand(2, 3, 3, 64, 64), INSTR)
    with pytest.raises(ValueError, match=r"got 1 images per sample"):
        model(torch.rand(2, 1, 3, 64, 64), INSTR)
    with pytest.raises(ValueError, match=r"\[B, N_cam, 3, H, W\]"):
        model(torch.rand(2, 3, 64, 64), INSTR)
    with pytest.raises(ValueError, match="appended_embeds must be"):
        model(_images(), INSTR, torch.randn(2, 4, 7))
    with pytest.raises(ValueError, match="2 image sets for 1 prompts"):
        model(_images(), INSTR[:1])


def test_other_image_sizes_are_resized(model):
    out = model(torch.rand(2, 2, 3, 96, 80), INSTR)
    assert out.vision_mask.sum(1).tolist() == [128, 128]


def test_save_and_load_folder_round_trip(model, tmp_path):
    model.save_pretrained(tmp_path / "bb")
    back = PrismaticBackbone.from_pretrained(tmp_path / "bb")
    imgs = _images()
    assert torch.equal(back(imgs, INSTR).final_hidden, model(imgs, INSTR).final_hidden)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        PrismaticBackbone.from_pretrained(tmp_path / "missing")
    (tmp_path / "bb" / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="lacks model.safetensors"):
        PrismaticBackbone.from_pretrained(tmp_path / "bb")


def test_packed_paths_equal_the_one_question_paths():
    m = build_tiny_vlm(seed=3).eval()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a non-degenerate random LM so answers are not all identical
        for p in m.language_model.model.layers.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.08)
    imgs = _images(2, seed=4)
    qs = [["what colour is the mug ?", "how many objects are on the table ?", "describe the scene ."],
          ["is there a red mug ?"]]
    ans = [["red", "two", "a red mug and a blue cube on the table"], ["yes"]]
    flat_imgs = torch.cat([imgs[s : s + 1].expand(len(qs[s]), -1, -1, -1, -1) for s in range(2)])
    packed = m.packed_answer_loss(imgs, qs, ans)
    single = m.answer_loss(flat_imgs, sum(qs, []), sum(ans, []))
    torch.testing.assert_close(packed, single, atol=1e-5, rtol=1e-5)
    gen_p = m.generate_packed(imgs, qs, [[3, 5, 7], [4]])
    gen_s = [m.generate(imgs[s : s + 1].expand(len(qs[s]), -1, -1, -1, -1), qs[s], 7) for s in range(2)]
    budgets = [[3, 5, 7], [4]]
    for s in range(2):
        for k, (a, b) in enumerate(zip(gen_p[s], gen_s[s])):
            # the packed path stops at its budget (in tokens); the single path ran 7 tokens
            assert m._encode([a])[0] == m._encode([b])[0][: budgets[s][k]]


def test_vision_feature_norm_layer_normalises_both_towers(model):
    from dataclasses import replace

    imgs = _images(2, seed=5).flatten(0, 1)
    vb = model.vision_backbone
    assert vb.feature_norm  # the tiny config turns it on
    with torch.no_grad():
        f = vb(imgs)  # [M, P, dino ‖ siglip]
    dd = model.config.dino["hidden_size"]
    for part in (f[..., :dd], f[..., dd:]):  # LayerNorm at init (weight 1, bias 0): per-token mean 0, std 1
        assert part.mean(-1).abs().max() < 1e-4
        assert torch.allclose(part.std(-1, unbiased=False), torch.ones(()), atol=1e-2)
    raw = PrismaticBackbone(replace(model.config, vision_feature_norm=False), model.tokenizer)
    raw.load_state_dict(model.state_dict())
    with torch.no_grad():
        assert not torch.allclose(raw.vision_backbone(imgs), f, atol=1e-3)


def test_patch_merger_concatenates_row_major_blocks():
    bb = build_tiny_vlm(seed=0, patch_size=4, projector_merge=2)  # 16x16 patches -> 8x8 tokens
    g = 16
    feats = torch.arange(g * g, dtype=torch.float32).view(1, g * g, 1)  # feature = patch index
    merged = bb.merge_patches(feats)
    assert merged.shape == (1, 64, 4)
    assert merged[0, 0].tolist() == [0, 1, 16, 17]  # top-left 2x2 block, row-major inside
    assert merged[0, 1].tolist() == [2, 3, 18, 19]
    assert merged[0, 8].tolist() == [32, 33, 48, 49]  # second block row
    assert build_tiny_vlm(seed=0).merge_patches(feats) is feats  # k = 1: Prismatic's projector


def test_patch4_merge2_keeps_the_token_count_and_round_trips(tmp_path):
    bb = build_tiny_vlm(seed=0, patch_size=4, projector_merge=2).eval()
    assert bb.vision_backbone.num_patches == 256 and bb.num_vision_tokens == build_tiny_vlm(seed=0).num_vision_tokens == 128
    imgs = _images()
    out = bb(imgs, ["pick up the red mug", "pick up the blue cube"])
    assert out.vision_mask.sum(1).tolist() == [128, 128]
    bb.save_pretrained(tmp_path / "m")
    again = PrismaticBackbone.from_pretrained(tmp_path / "m").eval()
    assert again.merge == 2
    torch.testing.assert_close(again(imgs, ["pick up the red mug", "pick up the blue cube"]).final_hidden, out.final_hidden)
    with pytest.raises(ValueError, match="projector_merge=3 must be >= 1 and divide the 16x16 patch grid"):
        build_tiny_vlm(seed=0, patch_size=4, projector_merge=3)
