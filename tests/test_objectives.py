"""L_anchor and L_align on a real tiny Qwen2 backbone (LoRA and full finetuning)."""

import pytest
import torch

from _tiny_backbone import TinyTestBackbone
from anchoralign.data.schema import Batch
from anchoralign.models.heads import BridgeAttentionHead
from anchoralign.models.policy import VLAPolicy
from anchoralign.objectives.align import AlignObjective
from anchoralign.objectives.anchor import AnchorTeacher, anchor_loss, resolve_layers
from functools import partial


def make_batch(B=4, K=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    acts = torch.zeros(B, K, 7)
    dirs = torch.tensor([[0.6, 0, 0], [0, -0.5, 0], [0, 0, 0.7], [0.01, 0, 0]])
    acts[..., :3] = dirs[torch.arange(B) % 4][:, None]
    acts[..., 6] = 1.0
    instr = ["pick the red mug", "place it on the plate", "pick the blue cube and place it on the plate", "pick up"][:B]
    return Batch(images=torch.rand(B, 2, 3, 32, 32, generator=g), instructions=instr * (B // len(instr)) + instr[: B % len(instr)],
                 proprio=torch.randn(B, 8, generator=g), actions=acts, action_is_pad=torch.zeros(B, K, dtype=torch.bool),
                 episode_index=torch.arange(B), frame_index=torch.zeros(B, dtype=torch.long))


def make_policy(finetune="lora"):
    torch.manual_seed(0)
    bb = TinyTestBackbone(lora_rank=4 if finetune == "lora" else 0)
    return VLAPolicy(bb, partial(BridgeAttentionHead, chunk_size=8, hidden_dim=32), num_action_queries=4, finetune=finetune)


def anchor_value(policy, teacher, batch):
    out = policy(batch)
    t = teacher.hidden_states(out.backbone, batch.images, batch.instructions)
    m = out.backbone.vision_mask | out.backbone.text_mask
    return anchor_loss(out.backbone.hidden_states, t, m), t


@pytest.mark.parametrize("finetune,mode", [("lora", "adapters_disabled"), ("full", "frozen_copy")])
def test_anchor_zero_at_init_positive_after_updates_and_no_graph(finetune, mode):
    policy = make_policy(finetune)
    teacher = AnchorTeacher(policy.backbone, mode)
    batch = make_batch()
    res, t = anchor_value(policy, teacher, batch)
    assert res.loss.item() < 1e-10
    assert res.per_layer.shape == (2,)
    # the teacher pass builds no autograd graph
    assert all(h.grad_fn is None and not h.requires_grad for h in t)
    opt = torch.optim.AdamW(policy.trainable_parameters(), lr=1e-2)
    for _ in range(3):
        out = policy(batch)
        opt.zero_grad()
        out.action.loss.backward()
        opt.step()
    res, _ = anchor_value(policy, teacher, batch)
    assert res.loss.item() > 1e-6
    # the anchor gradient reaches the student, never the teacher
    res.loss.backward()
    if teacher.copy is not None:
        assert all(p.grad is None for p in teacher.copy.parameters())
        assert isinstance(teacher.copy.lm_head, torch.nn.Identity)
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in policy.backbone.named_parameters() if p.requires_grad)


def test_lora_teacher_is_exactly_the_base_network():
    policy = make_policy("lora")
    # make the adapters non-trivial, then compare with a LoRA-free copy of the same base weights
    for n, p in policy.backbone.named_parameters():
        if "lora_B" in n:
            torch.nn.init.normal_(p, std=0.5)
    teacher = AnchorTeacher(policy.backbone, "adapters_disabled")
    batch = make_batch()
    out = policy(batch)
    t = teacher.hidden_states(out.backbone)
    base = policy.backbone.lm.get_base_model().model
    P = out.backbone.prefix_len
    with torch.no_grad(), policy.backbone.lm.disable_adapter():
        ref = base(inputs_embeds=out.backbone.inputs_embeds[:, :P], attention_mask=out.backbone.attention_mask[:, :P],
                   position_ids=out.backbone.position_ids[:, :P], output_hidden_states=True).hidden_states[1:]
    for a, b in zip(t, ref):
        assert torch.equal(a, b)
    assert (out.backbone.hidden_states[0][:, :P] - t[0]).abs().max() > 1e-4  # the student differs


def test_anchor_mask_and_reduction():
    s = (torch.ones(2, 5, 4),)
    t = (torch.zeros(2, 3, 4),)
    mask = torch.tensor([[1, 1, 0, 1, 1], [1, 0, 0, 1, 1]], dtype=torch.bool)
    assert anchor_loss(s, t, mask).loss.item() == pytest.approx(1.0)
    # sum: 3 masked positions × 4 features, averaged over 2 samples
    assert anchor_loss(s, t, mask, reduction="sum").loss.item() == pytest.approx(3 * 4 / 2)
    assert resolve_layers("all", 3) == [0, 1, 2] and resolve_layers([-1, 0], 3) == [0, 2]
    with pytest.raises(ValueError, match="anchor_layers has 5"):
        resolve_layers([5], 3)


@pytest.mark.parametrize("ablation", ["none", "shuffle", "scatter"])
def test_align_gradient_reaches_w_proj_and_backbone_never_lm_head(ablation):
    policy = make_policy("lora")
    obj = AlignObjective(policy.backbone.token_id, ablation=ablation)
    batch = make_batch()
    out = policy(batch)
    res = obj(out.align_logits, batch.actions, batch.action_is_pad)
    assert res.class_ids.tolist() == [0, 3, 4, -100]
    assert res.labelled_fraction.item() == pytest.approx(0.75)
    expected = {"none": ["forward", "right", "up"], "shuffle": ["right", "up", "left"], "scatter": ["purple", "music", "tree"]}
    _, tok = obj.targets(batch.actions, batch.action_is_pad)
    assert tok[:3].tolist() == [policy.backbone.token_id(w) for w in expected[ablation]] and tok[3] == -100
    policy.zero_grad()
    res.loss.backward()
    assert policy.align_head.proj.weight.grad.abs().sum() > 0
    lora_grads = [p.grad for n, p in policy.backbone.named_parameters() if "lora_" in n]
    assert lora_grads and any(g is not None and g.abs().sum() > 0 for g in lora_grads)
    assert policy.backbone.lm_head.weight.grad is None
    assert not policy.backbone.lm_head.weight.requires_grad
    # the action head is not on the align path
    assert all(p.grad is None for p in policy.action_head.parameters())


def test_align_full_finetune_lm_head_untouched_when_tied():
    policy = make_policy("full")
    w0 = policy.backbone.lm_head.weight.detach().clone()
    obj = AlignObjective(policy.backbone.token_id)
    opt = torch.optim.AdamW(policy.trainable_parameters(), lr=1e-2)
    batch = make_batch()
    for _ in range(2):
        out = policy(batch)
        opt.zero_grad()
        (out.action.loss + obj(out.align_logits, batch.actions).loss).backward()
        opt.step()
    assert torch.equal(policy.backbone.lm_head.weight, w0)
    assert any(p.requires_grad for p in policy.backbone.parameters())


def test_align_identity_init_reads_the_pretrained_lm():
    policy = make_policy("lora")
    batch = make_batch()
    out = policy(batch)
    ref = policy.backbone.lm_head(out.h_pre)
    assert torch.allclose(out.align_logits, ref, atol=1e-6)


def test_align_all_stationary_and_bad_words():
    policy = make_policy("lora")
    obj = AlignObjective(policy.backbone.token_id)
    logits = torch.randn(2, len(policy.backbone.tokenizer), requires_grad=True)
    res = obj(logits, torch.zeros(2, 8, 7))
    assert res.loss.item() == 0.0 and res.labelled_fraction.item() == 0.0
    res.loss.backward()

    def no_math(word):
        if word == "math":
            raise ValueError("'math' is not a single known token")
        return 1 + ["purple", "seven", "today", "music", "tree"].index(word)

    with pytest.raises(ValueError, match="target word 'math'"):
        AlignObjective(no_math, ablation="scatter")
    with pytest.raises(ValueError, match="tau must be > 0"):
        AlignObjective(policy.backbone.token_id, tau=0.0)


def test_frozen_copy_anchor_on_the_tiny_vlm_is_decoder_only():
    from anchoralign.models.backbones.factory import tiny_vlm

    torch.manual_seed(0)
    policy = VLAPolicy(tiny_vlm(pretrained=False), partial(BridgeAttentionHead, chunk_size=8), num_action_queries=4,
                       finetune="full")
    teacher = AnchorTeacher(policy.backbone, "frozen_copy")
    assert isinstance(teacher.copy.lm_head, torch.nn.Identity)
    assert teacher.copy.vision_backbone is None and teacher.copy.projector is None
    n_teacher = sum(p.numel() for p in teacher.copy.parameters())
    n_decoder = sum(p.numel() for p in policy.backbone.decoder.parameters())
    n_embed = policy.backbone.decoder.get_input_embeddings().weight.numel()
    assert isinstance(teacher.copy.decoder.get_input_embeddings(), torch.nn.Identity)
    assert n_teacher == n_decoder - n_embed  # the decoder layers alone: no token table, LM head or vision towers
    b = make_batch()
    b.images = torch.rand(4, 2, 3, 64, 64)
    res, t = anchor_value(policy, teacher, b)
    assert res.loss.item() < 1e-10 and all(h.grad_fn is None for h in t)


def test_labels_are_built_in_raw_action_units():
    """With asymmetric q01/q99 bounds a standing arm is not 'backward' (module.label_actions undoes the normalisation)."""
    from anchoralign.data.normalize import NormStats
    from anchoralign.training.module import AnchorAlignModule, ObjectiveConfig, OptimConfig

    ns = NormStats(action_q01=[-0.7, -1, -1, -1, -1, -1, 0], action_q99=[1.0, 1, 1, 1, 1, 1, 1],
                   proprio_q01=[-1] * 8, proprio_q99=[1] * 8)
    raw = torch.zeros(2, 8, 7)
    raw[1, :, 1] = -0.5  # moving right
    normed = torch.as_tensor(ns.normalize_action(raw))
    assert normed[0, 0, 0].item() == pytest.approx(-0.1765, abs=1e-3)  # zero motion normalises off zero
    policy = make_policy("lora")
    obj = AlignObjective(policy.backbone.token_id)
    raw_mod = AnchorAlignModule(policy, ObjectiveConfig(lambda_anchor=0.0), OptimConfig(), norm_stats=ns)
    assert obj.targets(raw_mod.label_actions(normed), None)[0].tolist() == [-100, 3]
    norm_mod = AnchorAlignModule(policy, ObjectiveConfig(lambda_anchor=0.0, label_space="normalized"), OptimConfig(), norm_stats=ns)
    assert obj.targets(norm_mod.label_actions(normed), None)[0].tolist() == [1, 3]  # the bias the raw space avoids
