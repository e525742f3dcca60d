"""Action heads standalone: shapes, the Pro gate, flow-matching schedule, losses, and that each can fit."""

import math

import pytest
import torch

from anchoralign.models.heads import BridgeAttentionHead, FlowMatchingDiTHead, HeadContext, OFTMLPHead
from anchoralign.models.heads.base import apply_rope
from anchoralign.models.heads.bridge_attention import BridgeAttentionBlock
from anchoralign.models.heads import flow_matching_dit as fm

D, L, B, K = 32, 3, 4, 8


def ctx(B=B, seed=0, T=20, Nr=6, Q=8):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[0, :3] = False
    return HeadContext(raw_states=tuple(r(B, Nr, D) for _ in range(L)), raw_mask=None,
                       query_states=tuple(r(B, Q, D) for _ in range(L)), tokens=r(B, T, D), tokens_mask=mask,
                       proprio=r(B, 1, D))


def targets(B=B, seed=1):
    return torch.rand(B, K, 7, generator=torch.Generator().manual_seed(seed)) * 2 - 1


@pytest.mark.parametrize("make", [
    lambda: BridgeAttentionHead(D, L, chunk_size=K, num_heads=4),
    lambda: FlowMatchingDiTHead(D, chunk_size=K, hidden_dim=32, num_layers=2, num_future_tokens=4),
    lambda: OFTMLPHead(D, chunk_size=K),
])
def test_shapes_and_loss(make):
    torch.manual_seed(0)
    head = make()
    c, a = ctx(), targets()
    out = head.predict(c)
    assert out.shape == (B, K, 7) and torch.isfinite(out).all()
    res = head.loss(c, a)
    assert res.loss.ndim == 0 and res.loss.item() > 0
    res.loss.backward()
    assert sum(p.grad.abs().sum() for p in head.parameters() if p.grad is not None) > 0
    with pytest.raises(ValueError, match="chunk_size"):
        head.loss(c, torch.zeros(B, K + 2, 7))


def test_bridge_gate_starts_at_zero_and_scales_logits_jointly():
    blk = BridgeAttentionBlock(D, D, num_heads=4)
    assert blk.gating_factor.item() == 0.0
    x, h_adp, h_t = torch.randn(2, K, D), torch.randn(2, 5, D), torch.randn(2, 6, D)
    captured = {}
    orig = torch.Tensor.softmax

    def spy(self, dim):
        out = orig(self, dim)
        captured["attn"] = out
        return out

    torch.Tensor.softmax = spy
    try:
        blk(x, h_adp, h_t)
    finally:
        torch.Tensor.softmax = orig
    attn = captured["attn"]  # [B, H, K, 8 + 5 + 6]
    assert attn.shape[-1] == K + 5 + 6
    assert torch.allclose(attn.sum(-1), torch.ones_like(attn.sum(-1)))  # one softmax over all keys
    task = attn[..., K + 5:]
    # tanh(0) = 0: raw-feature keys get equal (non-zero) weight, not zero weight
    assert torch.allclose(task, task[..., :1].expand_as(task)) and (task > 0).all()
    # one block per decoder layer
    head = BridgeAttentionHead(D, L, chunk_size=K)
    assert len(head.blocks) == L
    with pytest.raises(ValueError, match="one block per decoder layer"):
        head.predict(HeadContext(**{**ctx().__dict__, "raw_states": ctx().raw_states[:2]}))


def test_bridge_chunk_is_time_varying_at_inference():
    torch.manual_seed(0)
    head = BridgeAttentionHead(D, L, chunk_size=K).eval()
    out = head.predict(ctx())
    assert (out[:, 0] - out[:, 1]).abs().max() > 1e-5  # RoPE + per-step latents: rows differ


def test_rope_relative():
    q, k = torch.randn(1, 1, 6, 8), torch.randn(1, 1, 6, 8)
    # same vectors at every position: rotated dot products depend only on the position difference
    qq, kk = apply_rope(q[:, :, :1].expand(-1, -1, 6, -1)), apply_rope(k[:, :, :1].expand(-1, -1, 6, -1))
    s = qq @ kk.transpose(-1, -2)
    assert torch.allclose(s[0, 0, 1, 0], s[0, 0, 4, 3], atol=1e-5)


def test_flow_time_distribution_interpolation_and_euler(monkeypatch):
    torch.manual_seed(0)
    head = FlowMatchingDiTHead(D, chunk_size=K, hidden_dim=32, num_layers=2, repeated_diffusion_steps=3)
    t = head.sample_t(200_000, "cpu")
    assert t.min() >= 0 and t.max() <= 0.999
    # u ~ Beta(1.5, 1): E[u] = 0.6, so E[t] = 0.999 * 0.4
    assert t.mean().item() == pytest.approx(0.999 * 0.4, abs=3e-3)
    assert (t < 0.5).float().mean().item() == pytest.approx(1 - 0.5 ** 1.5, abs=5e-3)  # mass near the noise end
    # training target: x_t = (1-t)·ε + t·a, velocity a − ε, repeated R times
    seen = {}

    def fake_velocity(x_t, t_bucket, c):
        seen["x_t"], seen["tb"], seen["B"] = x_t, t_bucket, c.tokens.shape[0]
        return torch.zeros_like(x_t)

    monkeypatch.setattr(head, "velocity", fake_velocity)
    a = targets()
    torch.manual_seed(5)
    res = head.loss(ctx(), a)
    torch.manual_seed(5)
    noise = torch.randn(B * 3, K, 7)
    tt = head.sample_t(B * 3, "cpu")
    ar = a.repeat_interleave(3, 0)
    assert seen["B"] == B * 3
    assert torch.allclose(seen["x_t"], (1 - tt)[:, None, None] * noise + tt[:, None, None] * ar, atol=1e-6)
    assert torch.equal(seen["tb"], (tt * 1000).floor())
    assert res.loss.item() == pytest.approx(((ar - noise) ** 2).mean().item(), rel=1e-5)
    # inference: 4 Euler steps at buckets 0, 250, 500, 750 with dt = 1/4
    calls = []

    def const_velocity(x, tb, c):
        calls.append(tb[0].item())
        return torch.ones_like(x)

    monkeypatch.setattr(head, "velocity", const_velocity)
    torch.manual_seed(9)
    out = head.predict(ctx())
    torch.manual_seed(9)
    x0 = torch.randn(B, K, 7)
    assert calls == [0, 250, 500, 750]
    assert torch.allclose(out, x0 + 1.0)


def test_flow_cross_attention_respects_padding():
    torch.manual_seed(0)
    head = FlowMatchingDiTHead(D, chunk_size=K, hidden_dim=32, num_layers=2).eval()
    c = ctx()
    x, tb = torch.randn(B, K, 7), torch.full((B,), 100.0)
    v1 = head.velocity(x, tb, c)
    tokens = c.tokens.clone()
    tokens[0, :3] += 100.0  # change only padded positions of sample 0
    v2 = head.velocity(x, tb, HeadContext(**{**c.__dict__, "tokens": tokens}))
    assert torch.allclose(v1, v2, atol=1e-5)


def test_oft_needs_enough_queries():
    head = OFTMLPHead(D, chunk_size=K)
    with pytest.raises(ValueError, match="num_action_queries"):
        head.predict(ctx(Q=4))


@pytest.mark.parametrize("make,steps,bound", [
    (lambda: BridgeAttentionHead(D, L, chunk_size=K, num_heads=4), 80, 0.1),
    (lambda: OFTMLPHead(D, chunk_size=K), 80, 0.1),
])
def test_regression_heads_fit_a_context_dependent_target(make, steps, bound):
    torch.manual_seed(0)
    head = make()
    c = ctx(B=8, seed=3)
    # target depends on the context (a function of the query/raw states) and on the chunk step
    a = torch.tanh(c.query_states[-1][:, :1, :7] + c.raw_states[-1][:, :1, :7]).expand(-1, K, -1) * \
        torch.linspace(0.2, 1.0, K)[None, :, None]
    opt = torch.optim.AdamW(head.parameters(), lr=2e-3)
    first = None
    for _ in range(steps):
        loss = head.loss(c, a).loss
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < bound < first
    assert head.loss(c, a).loss.item() < bound
    assert math.isfinite(loss.item())


@pytest.mark.slow  # ~120 DiT steps
def test_flow_head_learns_to_sample_the_target():
    torch.manual_seed(0)
    head = FlowMatchingDiTHead(D, chunk_size=K, hidden_dim=32, num_layers=2, num_future_tokens=2, repeated_diffusion_steps=8)
    c = ctx(B=2, seed=3)
    a = torch.stack([torch.full((K, 7), 0.8), torch.full((K, 7), -0.6)])
    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    for _ in range(120):
        loss = head.loss(c, a).loss
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = head.eval().predict(c)
    assert (pred - a).abs().mean().item() < 0.25
