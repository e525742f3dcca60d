"""The training-cost benchmark: its FLOP model (by hand and against torch's counter) and a 2-step run."""

from __future__ import annotations

import json

import pytest
import torch

from anchoralign.benchmarks import flops as F
from anchoralign.benchmarks import train_cost as tc


def _toy() -> F.StepShape:
    return F.StepShape(
        batch=2, cameras=1, image_size=8,
        towers=(F.Tower(width=4, layers=1, mlp=8, heads=2, patch=4, prefix=1, used_layers=1),),
        decoder=F.Decoder(hidden=8, layers=1, heads=2, kv_heads=1, head_dim=4, intermediate=16, vocab=10),
        text_tokens=3, queries=2, chunk=2, head=F.BridgeHead(dim=8, heads=2, blocks=1),
        finetune="lora", lora_rank=2, proprio_dim=8, action_dim=7,
    )


def test_floor_matches_a_hand_computation_on_a_toy_config():
    # Toy: B=2, one camera, 8 px / patch 4 -> 4 patches; one tower (width 4, +1 CLS); LoRA r=2.
    # Sequence: 4 vision + 3 text = P=7, + 2 queries = T=9. Units: FLOPs; "lora(i,o)" terms below.
    B, r = 2, 2

    def lora_fwd(n, i, o):  # base + A + B
        return 2 * n * i * o + 2 * n * r * (i + o)

    def lora_bwd(n, i, o, dx=True):  # dB, dh, dA (+ dx through base and A)
        return 2 * n * r * (2 * o + i) + (2 * n * i * o + 2 * n * r * i if dx else 0)

    def full(n, i, o, dx=True):
        return 2 * n * i * o, 2 * n * i * o * (2 if dx else 1)

    fwd = bwd = 0
    # tower: 2 images x 5 tokens; conv 48->4 on 4 patches (frozen, no backward)
    n = 2 * 5
    fwd += 2 * (2 * 4) * 48 * 4
    fwd += 3 * lora_fwd(n, 4, 4); bwd += 3 * lora_bwd(n, 4, 4, dx=False)  # q, k, v read frozen embeddings
    fwd += 4 * 2 * 2 * 5 * 5 * 2; bwd += 2 * (4 * 2 * 2 * 5 * 5 * 2)  # attention, 2 heads of 2
    for i, o in ((4, 4), (4, 8), (8, 4)):  # out, fc1, fc2
        fwd += lora_fwd(n, i, o); bwd += lora_bwd(n, i, o)
    # projector on 2 x 4 patches: 4 -> 16 -> 8 -> 8
    for i, o in ((4, 16), (16, 8), (8, 8)):
        fwd += lora_fwd(8, i, o); bwd += lora_bwd(8, i, o)
    # decoder over T=9 per sample: q 8->8, k 8->4, v 8->4, o 8->8, gate/up 8->16, down 16->8
    n = B * 9
    for i, o in ((8, 8), (8, 4), (8, 4), (8, 8), (8, 16), (8, 16), (16, 8)):
        fwd += lora_fwd(n, i, o); bwd += lora_bwd(n, i, o)
    fwd += 4 * B * 2 * 9 * 9 * 4; bwd += 2 * 4 * B * 2 * 9 * 9 * 4
    # proprio 8->8 (input is data), 8->8
    for (a, b2) in (full(B, 8, 8, dx=False), full(B, 8, 8)):
        fwd += a; bwd += b2
    # head: fc1 on the 2 latents once; block: q/k_self/v_self/o/ffn on B*K=4, adapter k/v on B*(Q+1)=6,
    # task k/v on B*4 vision states; attention over K + Q + 1 + 4 = 9 keys; fc2 8->7
    terms = [full(2, 8, 8)] + [full(4, 8, 8)] * 5 + [full(6, 8, 8)] * 2 + [full(8, 8, 8)] * 2 + [full(4, 8, 7)]
    for a, b2 in terms:
        fwd += a; bwd += b2
    fwd += 4 * B * 2 * 2 * 9 * 4; bwd += 2 * 4 * B * 2 * 2 * 9 * 4
    # align head: W_proj 8->8 and the LM head 8->10 on h_pre, forward only in BC
    fwd += 2 * B * 8 * 8 + 2 * B * 8 * 10
    bc = fwd + bwd
    # teacher: base decoder over P=7, no backward
    anchor = 2 * B * 7 * (8 * 8 + 8 * 4 + 8 * 4 + 8 * 8 + 8 * 16 + 8 * 16 + 16 * 8) + 4 * B * 2 * 7 * 7 * 4

    s = _toy()
    assert (s.prefix, s.seq, s.vision_tokens) == (7, 9, 4)
    got = F.step_flops(s)
    assert got.fwd == pytest.approx(fwd) and got.bwd == pytest.approx(bwd)
    assert F.anchor_flops(s).total == pytest.approx(anchor)
    assert F.floor_ratio(s) == pytest.approx(1 + anchor / bc)
    assert F.floor_ratio(s) > 1
    # L_align's backward: W_proj (dW + dx) and the LM head's input gradient
    assert F.step_flops(s, align_trains=True).bwd - got.bwd == pytest.approx(2 * (2 * B * 8 * 8) + 2 * B * 8 * 10)
    # anchor_input=teacher_towers: + the forward of the base towers and projector (what BC's step runs forward)
    from dataclasses import replace

    vis_fwd = sum(v[0] for k, v in F.step_flops(replace(s, finetune="frozen")).parts.items()
                  if k.startswith(("vision", "projector")))
    assert vis_fwd > 0
    assert F.anchor_flops(s, teacher_towers=True).total == pytest.approx(anchor + vis_fwd)
    assert F.floor_ratio(s, teacher_towers=True) == pytest.approx(1 + (anchor + vis_fwd) / bc)


@pytest.fixture(scope="module")
def tiny_arms():
    policy, modules, opt, cfgs = tc.build_arms("tiny_vlm", list(tc.PRESETS["tiny_vlm"].overrides))
    return policy, modules, opt


def _counted(fn) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    fc = FlopCounterMode(display=False)
    with fc:
        fn()
    return float(fc.get_total_flops())


def _no_backbone_attention(f: F.Flops, which: int) -> float:
    # torch's counter does not see CPU SDPA (the backbone's attention); the head's matmuls it does see
    return sum(v[which] for k, v in f.parts.items() if not k.endswith(".attn") or k == "head.attn")


def test_flop_model_equals_torch_flop_counter_on_the_tiny_policy(tiny_arms):
    policy, modules, _ = tiny_arms
    B = 1
    batch = tc.synthetic_batch(policy, B, "cpu")
    prefix = policy.backbone(batch.images[:1], batch.instructions[:1]).inputs_embeds.shape[1]
    shape = F.shape_of(policy, B, prefix - policy.backbone.num_vision_tokens)
    model = F.step_flops(shape)
    holder = {}
    # as a training step runs it: a locator read at the episode's start hands the step its answer
    g = torch.zeros(B, 5) if policy.reads_locator_once else None
    fwd = _counted(lambda: holder.setdefault("out", policy(batch, grounding=g)))
    bwd = _counted(lambda: holder["out"].action.loss.backward())
    assert fwd == pytest.approx(_no_backbone_attention(model, 0), rel=1e-9)
    assert bwd == pytest.approx(_no_backbone_attention(model, 1), rel=1e-9)
    # the teacher: adapters disabled, prefix only
    teacher = modules["full"].anchor
    out = holder["out"].backbone
    t = _counted(lambda: teacher.hidden_states(out, batch.images, batch.instructions))
    towers = teacher.input == "teacher_towers"  # the default: the teacher runs its own towers + projector
    assert t == pytest.approx(_no_backbone_attention(F.anchor_flops(shape, teacher_towers=towers), 0), rel=1e-9)
    policy.zero_grad(set_to_none=True)
    # a locator read in every step (read_at=every), on one camera's tokens or on all
    from dataclasses import replace

    from anchoralign.models.grounding import TargetLocator

    loc = policy.locator
    try:
        for camera in (0, None):  # (read_at=every has no wrist refinement; token slots are per camera count)
            cfg = replace(loc.cfg, read_at="every", camera=camera, refine_camera=None, token_positions=False)
            policy.locator = TargetLocator(policy.hidden_size, int(policy.backbone.num_layers), cfg,
                                           int(policy.backbone.num_cameras))
            s = F.shape_of(policy, B, prefix - policy.backbone.num_vision_tokens)
            assert s.locator_cameras == (1 if camera == 0 else policy.backbone.num_cameras)
            assert _counted(lambda: policy(batch)) == pytest.approx(_no_backbone_attention(F.step_flops(s), 0), rel=1e-9)
    finally:
        policy.locator = loc


def test_two_step_run_writes_the_schema(tmp_path):
    out = tmp_path / "cost.json"
    res = tc.main(["backbone=tiny_vlm", "steps=2", "warmup=0", "batch_size=2", "threads=1", f"out={out}"])
    data = json.loads(out.read_text())
    assert data == json.loads(json.dumps(res))
    assert {"backbone", "batch_size", "steps", "floor_ratio", "arms"} <= set(data)
    assert data["backbone"] == "tiny_vlm" and data["batch_size"] == 2 and data["steps"] == 2
    assert set(data["arms"]) == {"bc", "anchor_only", "align_only", "full", "cotrain", "cotrain_ki"}
    assert data["vqa_batch"] == 1 and data["fast_tokens_per_chunk"] >= 1  # half the robot batch of 2
    keys = {"s_per_step_median", "ratio_vs_bc", "peak_mem_mb", "params_trainable", "params_frozen", "params_anchor"}
    for arm, a in data["arms"].items():
        assert keys <= set(a), arm
        assert a["s_per_step_median"] > 0 and a["peak_mem_mb"] >= 0
        assert a["params_anchor"] == 0  # LoRA: the teacher is the same weights with the adapters off
        assert a["params_trainable"] > 0 and a["params_frozen"] > 0
    assert data["arms"]["bc"]["ratio_vs_bc"] == 1.0
    assert 1.0 < data["floor_ratio"] < 2.0
    assert data["sequence"]["total"] == data["sequence"]["prefix"] + data["sequence"]["queries"]


def test_full_finetuning_anchor_owns_a_frozen_copy_without_lm_head():
    policy, modules, _, _ = tc.build_arms("tiny_vlm", ["backbone.pretrained=false", "backbone.lora.enabled=false",
                                                       "policy.finetune=full"])
    counts = {arm: tc.param_counts(policy, m)["params_anchor"] for arm, m in modules.items()}
    assert counts["bc"] == 0 and counts["align_only"] == 0
    assert counts["anchor_only"] == counts["full"]
    if modules["full"].anchor.input == "teacher_towers":  # the default: towers, projector, decoder, token table
        expected = sum(p.numel() for p in policy.backbone.parameters())  # the tied LM head counts once
        assert counts["full"] == expected
    else:  # student_embeds: the decoder alone (no towers, no LM head, no token table: it is fed embeddings)
        dec = policy.backbone.decoder
        assert counts["full"] == sum(p.numel() for n, p in dec.named_parameters() if not n.startswith("embed_tokens"))
    assert not any(p.requires_grad for p in modules["full"].anchor.parameters())


def test_bad_arguments_say_what_to_do():
    with pytest.raises(SystemExit, match="unknown key"):
        tc.parse_args(["stepz=3"])
    with pytest.raises(SystemExit, match="steps must be"):
        tc.parse_args(["steps=0"])
    with pytest.raises(SystemExit, match="no backbone config"):
        tc.build_arms("nope", [])


def test_flop_model_counts_the_patch_merger():
    from anchoralign.models.backbones.tiny import build_tiny_vlm

    bb = build_tiny_vlm(seed=0, patch_size=4, projector_merge=2)
    s = F.StepShape(batch=1, cameras=2, image_size=64, towers=F.towers_of(bb.config), decoder=F.decoder_of(bb.config),
                    text_tokens=10, queries=4, chunk=8, head=F.BridgeHead(dim=128, heads=4, blocks=4), merge=2)
    assert s.patches == 256 and s.vision_tokens == bb.num_vision_tokens == 128
    f = F.Flops()
    F._projector(f, s, "full", True, 0, "projector")
    feats = torch.zeros(2, 256, bb.vision_backbone.embed_dim)
    assert _counted(lambda: bb.projector(bb.merge_patches(feats))) == pytest.approx(f.parts["projector"][0], rel=1e-9)
