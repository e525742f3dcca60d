"""The policy on the tiny VLM (random init): outputs, finetuning arms, export/ckpt -> RolloutPolicy."""

from functools import partial

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from anchoralign.data.schema import Batch
from anchoralign.evaluation.policy_api import RolloutPolicy
from anchoralign.models.heads import BridgeAttentionHead, FlowMatchingDiTHead, OFTMLPHead
from anchoralign.models.policy import VLAPolicy, build_policy
from anchoralign.models.rollout import PolicyLoadError, VLARolloutPolicy, load_rollout_policy
from anchoralign.training.export import export_policy
from anchoralign.training.module import AnchorAlignModule, ObjectiveConfig, OptimConfig

from _policy_inputs import Obs, stats  # noqa: E402  (tests/ is on sys.path)

LORA = {"enabled": True, "r": 4, "alpha": 8}
CONFIG = {
    "backbone": {"_target_": "anchoralign.models.backbones.factory.tiny_vlm", "pretrained": False, "num_cameras": 2,
                 "lora": LORA},
    "action_head": {"_target_": "anchoralign.models.heads.BridgeAttentionHead", "_partial_": True, "chunk_size": 8,
                    "num_heads": 4},
    "policy": {"num_action_queries": 8, "finetune": "lora"},
}


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return build_policy(OmegaConf.create(CONFIG))


def batch(B=3, K=8):
    g = torch.Generator().manual_seed(0)
    a = torch.rand(B, K, 7, generator=g) * 2 - 1
    a[..., 6] = (a[..., 6] > 0).float()
    return Batch(images=torch.rand(B, 2, 3, 64, 64, generator=g),
                 instructions=["pick up the red mug and place it on the plate", "pick up the cube", "place it"][:B],
                 proprio=torch.randn(B, 8, generator=g), actions=a, action_is_pad=torch.zeros(B, K, dtype=torch.bool),
                 episode_index=torch.arange(B), frame_index=torch.zeros(B, dtype=torch.long))


def test_forward_outputs(policy):
    b = batch()
    out = policy(b)
    d = policy.hidden_size
    bo = out.backbone
    assert len(bo.hidden_states) == policy.backbone.num_layers
    assert out.h_pre.shape == (3, d)
    assert out.align_logits.shape == (3, len(policy.backbone.tokenizer))
    ctx = out.head_context
    nv = int(bo.vision_mask[0].sum())
    assert ctx.raw_states[0].shape == (3, nv, d) and ctx.query_states[0].shape == (3, 8, d)
    # raw states are exactly the vision positions, query states the appended ones
    assert torch.equal(ctx.raw_states[1][0], bo.hidden_states[1][0][bo.vision_mask[0]])
    assert torch.equal(ctx.query_states[2][1], bo.hidden_states[2][1][bo.appended_mask[1]])
    # h_pre is the last instruction token, right before the first query
    assert (bo.last_text_index == bo.inputs_embeds.shape[1] - 9).all()
    assert out.action.loss.item() > 0
    assert policy.predict_actions(b.images, b.instructions, b.proprio).shape == (3, 8, 7)


@pytest.mark.parametrize("head", [partial(FlowMatchingDiTHead, chunk_size=8, hidden_dim=32, num_layers=2),
                                  partial(OFTMLPHead, chunk_size=8)])
def test_other_heads(policy, head):
    p = VLAPolicy(policy.backbone, head, num_action_queries=8, finetune="lora")
    b = batch()
    out = p(b)
    out.action.loss.backward()
    assert p.predict_actions(b.images, b.instructions, b.proprio).shape == (3, 8, 7)
    assert p.action_queries.grad is not None and p.action_queries.grad.abs().sum() > 0


def test_finetune_arms():
    from anchoralign.models.backbones.factory import tiny_vlm

    frozen = VLAPolicy(tiny_vlm(pretrained=False), partial(BridgeAttentionHead, chunk_size=8), num_action_queries=4,
                       finetune="frozen")
    assert not any(p.requires_grad for p in frozen.backbone.parameters())
    assert all(p.requires_grad for p in frozen.action_head.parameters())
    full = VLAPolicy(tiny_vlm(pretrained=False), partial(BridgeAttentionHead, chunk_size=8), num_action_queries=4,
                     finetune="full")
    assert not any(p.requires_grad for p in full.backbone.lm_head.parameters())
    assert sum(p.requires_grad for p in full.backbone.parameters()) > 10
    with pytest.raises(ValueError, match="no LoRA adapters"):
        VLAPolicy(tiny_vlm(pretrained=False), partial(BridgeAttentionHead, chunk_size=8), finetune="lora")
    with pytest.raises(ValueError, match="finetune must be one of"):
        VLAPolicy(tiny_vlm(pretrained=False), partial(BridgeAttentionHead, chunk_size=8), finetune="half")
    with pytest.raises(ValueError, match="num_action_queries"):
        VLAPolicy(tiny_vlm(pretrained=False), partial(OFTMLPHead, chunk_size=8), num_action_queries=4,
                  finetune="frozen").predict_actions(*[batch().images, batch().instructions, batch().proprio])


def test_frozen_and_lora_arms_start_from_the_same_new_modules():
    """LoRA's A matrices draw from the generator and the frozen arm's backbone does not; the policy's
    own modules (queries, head, locator) are drawn after a reseed, so both arms start from the same ones."""
    cfg = {**CONFIG, "seed": 3, "policy": {**CONFIG["policy"], "locator": {"token_layer": 0, "width": 16}}}
    frozen = {**cfg, "backbone": {**CONFIG["backbone"], "lora": {"enabled": False}},
              "policy": {**cfg["policy"], "finetune": "frozen"}}
    a, b = build_policy(OmegaConf.create(cfg)), build_policy(OmegaConf.create(frozen))
    own = [n for n, _ in a.named_parameters() if not n.startswith("backbone.")]
    assert any(n.startswith("locator") for n in own) and any(n.startswith("action_head.") for n in own)
    pa, pb = dict(a.named_parameters()), dict(b.named_parameters())
    for n in own:
        torch.testing.assert_close(pa[n], pb[n], rtol=0, atol=0, msg=n)
    head = next(n for n in own if n.startswith("action_head."))
    assert not torch.equal(dict(build_policy(OmegaConf.create({**cfg, "seed": 4})).named_parameters())[head], pa[head])
    # warmup_seed draws them, when set; the global generator goes on from where the backbone left it
    fixed = build_policy(OmegaConf.create({**cfg, "seed": 4, "warmup_seed": 3}))
    torch.testing.assert_close(dict(fixed.named_parameters())[head], pa[head], rtol=0, atol=0)
    torch.manual_seed(11)
    build_policy(OmegaConf.create({**cfg, "seed": 4, "warmup_seed": 3}))
    after = torch.rand(3)
    torch.manual_seed(11)
    instantiate_backbone_only = build_policy(OmegaConf.create({**cfg, "seed": 4, "warmup_seed": 5}))  # other head draws
    assert instantiate_backbone_only is not None and torch.equal(torch.rand(3), after)


def _check_rollout(rp, policy, ns):
    assert isinstance(rp, RolloutPolicy)
    obs = Obs()
    rp.reset()
    a = rp.act_chunk(obs)
    assert a.shape == (rp.chunk_size, 7) and a.dtype == np.float32
    assert set(np.unique(a[:, 6])) <= {0.0, 1.0}
    # de-normalised with the stored stats: translation of q01/q99 = -0.5/0.5 is the normalised value / 2
    images, instr, prop = rp._inputs(obs)
    raw = policy.predict_actions(images, instr, prop)[0].numpy()
    np.testing.assert_allclose(a[:, :6], ns.unnormalize_action(raw)[: rp.chunk_size, :6], atol=1e-5)
    np.testing.assert_array_equal(a[:, 6], (raw[: rp.chunk_size, 6] > 0.5).astype(np.float32))
    assert 0 <= rp.diagnose(obs) < 6


def test_export_and_checkpoint_roundtrip(policy, tmp_path):
    ns = stats()
    policy.eval()
    meta = {"cameras": ["front", "wrist"], "image_size": 64, "crop_area": 0.9}
    export_policy(policy, tmp_path / "export", CONFIG, ns, meta)
    rp = load_rollout_policy(tmp_path / "export")
    assert rp.chunk_size == 8 and rp.full_chunk_size == 8
    _check_rollout(rp, rp.policy, ns)
    # the loaded weights are the trained ones
    for (k, v), (k2, v2) in zip(policy.state_dict().items(), rp.policy.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    # replanning: only the first k actions of each chunk are executed
    rp3 = load_rollout_policy(tmp_path / "export", replan_every=3)
    assert rp3.chunk_size == 3 and rp3.act_chunk(Obs()).shape == (3, 7)
    with pytest.raises(ValueError, match="replan_every must be in"):
        load_rollout_policy(tmp_path / "export", replan_every=9)
    # a Lightning-style checkpoint with the module's payload
    module = AnchorAlignModule(policy, ObjectiveConfig(), OptimConfig(), norm_stats=ns, config=CONFIG, meta=meta)
    ckpt = {"state_dict": module.state_dict()}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, tmp_path / "last.ckpt")
    rc = load_rollout_policy(tmp_path / "last.ckpt")
    _check_rollout(rc, rc.policy, ns)
    np.testing.assert_allclose(rc.act_chunk(Obs(1)), rp.act_chunk(Obs(1)), atol=1e-5)


def test_rollout_errors(policy, tmp_path):
    with pytest.raises(PolicyLoadError, match="no normalisation stats"):
        VLARolloutPolicy(policy, None)
    with pytest.raises(PolicyLoadError, match="does not exist"):
        load_rollout_policy(tmp_path / "nope")
    (tmp_path / "half").mkdir()
    with pytest.raises(PolicyLoadError, match=r"lacks \['model.safetensors'"):
        load_rollout_policy(tmp_path / "half")
    module = AnchorAlignModule(policy, ObjectiveConfig(), OptimConfig(), norm_stats=None, config=CONFIG)
    ckpt = {"state_dict": module.state_dict()}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, tmp_path / "nostats.ckpt")
    with pytest.raises(PolicyLoadError, match="no normalisation stats"):
        load_rollout_policy(tmp_path / "nostats.ckpt")
    ckpt["anchoralign"]["norm_stats"] = stats().to_dict()
    ckpt["anchoralign"]["action_dim"] = 14
    torch.save(ckpt, tmp_path / "dim.ckpt")
    with pytest.raises(PolicyLoadError, match="14-D actions"):
        load_rollout_policy(tmp_path / "dim.ckpt")
    p = VLAPolicy(policy.backbone, partial(BridgeAttentionHead, chunk_size=8, action_dim=7), num_action_queries=8)
    p.action_head.action_dim = 6
    with pytest.raises(PolicyLoadError, match="6-D actions"):
        VLARolloutPolicy(p, stats())


def test_the_runners_diagnose_after_act_chunk_reads_the_same_backbone_pass(policy):
    """The runner asks act_chunk(obs) and then diagnose(obs) on the same observation: the language
    reading reuses that pass's pre-action state (one backbone pass, not two) and answers exactly what
    a fresh pass would; another observation, or a new episode, gets its own pass."""
    ro = VLARolloutPolicy(policy, stats(), {"image_size": 64})
    calls = []
    hook = policy.backbone.register_forward_hook(lambda *a: calls.append(1))
    try:
        words = []
        for seed in range(4):
            obs = Obs(seed)
            ro.reset()
            ro.act_chunk(obs)
            n = len(calls)
            words.append(ro.diagnose(obs))
            assert len(calls) == n, "diagnose(obs) after act_chunk(obs) ran the backbone again"
            assert ro.diagnose(Obs(seed + 10)) is not None and len(calls) == n + 1  # another obs: a pass of its own
        fresh = VLARolloutPolicy(policy, stats(), {"image_size": 64})
        assert words == [fresh.diagnose(Obs(s)) for s in range(4)]
        assert len(set(words)) > 1  # the four observations are not read alike, so equality above says something
        obs = Obs(0)
        ro.act_chunk(obs)
        ro.reset()  # a new episode forgets the last pass
        n = len(calls)
        ro.diagnose(obs)
        assert len(calls) == n + 1
    finally:
        hook.remove()
