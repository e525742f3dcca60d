"""GR00T-style flow-matching DiT action head, as StarVLA's QwenGR00T (docs/design.md §6.4).

Tokens [state (1), future (F), action (K)] run through DiT blocks that alternate
cross-attention to the VLM's final-norm tokens (even blocks, padding masked as StarVLA)
and self-attention (odd blocks); every block's pre-norm is AdaLN on the timestep
embedding. Training: u ~ Beta(1.5, 1), t = 0.999·(1 − u) (NVIDIA's map), noise ε,
x_t = (1 − t)·ε + t·a, target velocity a − ε, L2 over the action tokens, the VLM
features tiled R times (repeated_diffusion_steps). Inference: 4 forward-Euler steps from
t = 0 (noise) to t = 1 (data), t_k = k/4, timestep buckets floor(1000·t).
Widths scale from config (GR00T's DiT-B is 768 wide, 16 blocks; the tiny default is small).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from anchoralign.models.heads.base import ActionHead, HeadContext, HeadLoss, masked_mean

NUM_TIMESTEP_BUCKETS = 1000
NOISE_S = 0.999


def sinusoid(t: torch.Tensor, dim: int) -> torch.Tensor:
    """[..] float timesteps -> [.., dim]: first half sin, second half cos (GR00T's action encoder)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    ang = t.float()[..., None] * freqs
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class AdaLayerNorm(nn.Module):
    """LN without affine, modulated by (scale, shift) from the timestep embedding."""

    def __init__(self, dim: int, eps: float = 1e-5):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=eps)
        self.linear = nn.Linear(dim, 2 * dim)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        scale, shift = self.linear(F.silu(temb)).unsqueeze(1).chunk(2, dim=-1)
        return self.norm(x) * (1 + scale) + shift


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int, kv_dim: int | None = None):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"flow_matching_dit: hidden_dim {dim} is not divisible by num_heads {num_heads}")
        kv_dim = kv_dim or dim
        self.h = num_heads
        self.q, self.k, self.v = nn.Linear(dim, dim), nn.Linear(kv_dim, dim), nn.Linear(kv_dim, dim)
        self.o = nn.Linear(dim, dim)

    def forward(self, x, context=None, context_mask=None):
        context = x if context is None else context
        B, N, D = x.shape
        split = lambda t: t.view(B, t.shape[1], self.h, D // self.h).transpose(1, 2)  # noqa: E731
        mask = None if context_mask is None else context_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(split(self.q(x)), split(self.k(context)), split(self.v(context)), attn_mask=mask)
        return self.o(out.transpose(1, 2).reshape(B, N, D))


class DiTBlock(nn.Module):
    def __init__(self, dim: int, num_heads: int, cross_dim: int | None, dropout: float):
        super().__init__()
        self.is_cross = cross_dim is not None
        self.norm1 = AdaLayerNorm(dim)
        self.attn = Attention(dim, num_heads, kv_dim=cross_dim)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False)
        self.ff = nn.Sequential(
            nn.Linear(dim, 4 * dim), nn.GELU(approximate="tanh"), nn.Dropout(dropout), nn.Linear(4 * dim, dim), nn.Dropout(dropout))
        self.drop = nn.Dropout(dropout)

    def forward(self, x, temb, context, context_mask):
        h = self.norm1(x, temb)
        h = self.attn(h, context, context_mask) if self.is_cross else self.attn(h)
        x = x + self.drop(h)
        return x + self.ff(self.norm2(x))


class FlowMatchingDiTHead(ActionHead):
    def __init__(
        self,
        vlm_dim: int,
        chunk_size: int = 8,
        action_dim: int = 7,
        hidden_dim: int = 128,
        num_layers: int = 4,
        num_heads: int = 4,
        num_future_tokens: int = 8,
        dropout: float = 0.0,
        repeated_diffusion_steps: int = 4,
        num_inference_steps: int = 4,
        beta_alpha: float = 1.5,
        beta_beta: float = 1.0,
    ):
        super().__init__()
        self.chunk_size, self.action_dim = int(chunk_size), int(action_dim)
        d = int(hidden_dim)
        self.repeats = int(repeated_diffusion_steps)
        self.num_inference_steps = int(num_inference_steps)
        if self.repeats < 1 or self.num_inference_steps < 1:
            raise ValueError("flow_matching_dit: repeated_diffusion_steps and num_inference_steps must be >= 1")
        self.beta = torch.distributions.Beta(torch.tensor(float(beta_alpha)), torch.tensor(float(beta_beta)))
        self.state_encoder = nn.Sequential(nn.Linear(vlm_dim, d), nn.ReLU(), nn.Linear(d, d))
        self.action_w1 = nn.Linear(self.action_dim, d)
        self.action_w2 = nn.Linear(2 * d, d)
        self.action_w3 = nn.Linear(d, d)
        self.position_embedding = nn.Parameter(torch.randn(self.chunk_size, d) * 0.02)
        self.future_tokens = nn.Parameter(torch.randn(int(num_future_tokens), d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(256, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(
            DiTBlock(d, num_heads, vlm_dim if i % 2 == 0 else None, dropout) for i in range(int(num_layers)))
        self.norm_out = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.proj_out_1 = nn.Linear(d, 2 * d)
        self.proj_out_2 = nn.Linear(d, d)
        self.action_decoder = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, self.action_dim))

    def velocity(self, x_t, t_bucket, ctx: HeadContext) -> torch.Tensor:
        """Predicted velocity [B, K, A] for noisy actions x_t at integer timestep buckets [B]."""
        tau = sinusoid(t_bucket, self.action_w1.out_features).unsqueeze(1).expand(-1, x_t.shape[1], -1)
        a = self.action_w3(F.silu(self.action_w2(torch.cat([self.action_w1(x_t), tau.to(x_t.dtype)], -1))))
        a = a + self.position_embedding[: x_t.shape[1]]
        B = x_t.shape[0]
        state = self.state_encoder(ctx.proprio)  # [B, 1, d]
        h = torch.cat([state, self.future_tokens.unsqueeze(0).expand(B, -1, -1), a], dim=1)
        temb = self.time_mlp(sinusoid(t_bucket, 256).to(x_t.dtype))
        for blk in self.blocks:
            h = blk(h, temb, ctx.tokens, ctx.tokens_mask)
        shift, scale = self.proj_out_1(F.silu(temb)).unsqueeze(1).chunk(2, dim=-1)
        h = self.proj_out_2(self.norm_out(h) * (1 + scale) + shift)
        return self.action_decoder(h[:, -x_t.shape[1]:])

    @staticmethod
    def _tile(ctx: HeadContext, r: int) -> HeadContext:
        if r == 1:
            return ctx
        rep = lambda t: None if t is None else t.repeat_interleave(r, dim=0)  # noqa: E731
        return HeadContext(
            raw_states=(), raw_mask=None, query_states=(), tokens=rep(ctx.tokens),
            tokens_mask=rep(ctx.tokens_mask), proprio=rep(ctx.proprio))

    def sample_t(self, n: int, device) -> torch.Tensor:
        u = self.beta.sample((n,)).to(device)
        return NOISE_S * (1.0 - u)  # t in [0, 0.999], concentrated near 0 (the noise end)

    def loss(self, ctx: HeadContext, actions: torch.Tensor, is_pad: torch.Tensor | None = None) -> HeadLoss:
        self.check_targets(actions)
        r = self.repeats
        ctx_r = self._tile(ctx, r)
        a = actions.repeat_interleave(r, dim=0)
        pad = None if is_pad is None else is_pad.repeat_interleave(r, dim=0)
        noise = torch.randn_like(a)
        t = self.sample_t(a.shape[0], a.device)
        x_t = (1 - t)[:, None, None] * noise + t[:, None, None] * a
        target = a - noise
        t_bucket = (t * NUM_TIMESTEP_BUCKETS).floor()
        v = self.velocity(x_t, t_bucket, ctx_r)
        loss = masked_mean((v - target) ** 2, pad)
        return HeadLoss(loss=loss, metrics={"t_mean": t.mean().detach()})

    @torch.no_grad()
    def predict(self, ctx: HeadContext) -> torch.Tensor:
        B = ctx.batch_size
        x = torch.randn(B, self.chunk_size, self.action_dim, device=ctx.tokens.device, dtype=ctx.tokens.dtype)
        dt = 1.0 / self.num_inference_steps
        for k in range(self.num_inference_steps):
            t_bucket = torch.full((B,), float(int(k * dt * NUM_TIMESTEP_BUCKETS)), device=x.device)
            x = x + dt * self.velocity(x, t_bucket, ctx)
        return x
