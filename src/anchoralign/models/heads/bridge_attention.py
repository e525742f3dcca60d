"""VLA-Adapter's Bridge Attention regression head, Pro form (docs/design.md §6.3).

One policy block per decoder layer: block i conditions the K action latents on layer i's
raw VLM states (vision positions) and action-query states, the query keys joined by the
projected proprio. Scores of the three key sets (self, adapter = queries+proprio, task =
raw) share ONE softmax; the raw-feature *logits* are scaled by tanh(g) with g = 0 at init
(so those keys start at uniform weight, not zero). RoPE on queries and keys, not values.
Block update: x <- ReLU(Linear(LN(attn + x))) (no FFN residual, as the reference).
Output LN -> Linear(d -> 7); L1 loss.

Deviations, on purpose (no released checkpoint is loaded here, pitfalls §85-86):
- x0 is a learned [K, d] latent (LN -> Linear -> ReLU) in training and inference alike,
  instead of LN of 0.02-noise in training and LN(0) at inference.
- Hidden states are taken AT the query positions, not one position before them.
- RoPE uses the rotate-half layout; the unused FiLM generator is not built.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from anchoralign.models.heads.base import ActionHead, HeadContext, HeadLoss, apply_rope, masked_mean


class BridgeAttentionBlock(nn.Module):
    def __init__(self, dim: int, vlm_dim: int, num_heads: int, rope_base: float = 10000.0):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"bridge_attention: hidden_dim {dim} is not divisible by num_heads {num_heads}")
        self.h, self.hd, self.rope_base = num_heads, dim // num_heads, rope_base
        self.q_proj = nn.Linear(dim, dim)
        self.k_self, self.v_self = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.k_adapter, self.v_adapter = nn.Linear(vlm_dim, dim), nn.Linear(vlm_dim, dim)
        self.k_task, self.v_task = nn.Linear(vlm_dim, dim), nn.Linear(vlm_dim, dim)
        self.o_proj = nn.Linear(dim, dim)
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())
        self.gating_factor = nn.Parameter(torch.zeros(1))

    def _split(self, x: torch.Tensor) -> torch.Tensor:
        B, N, _ = x.shape
        return x.view(B, N, self.h, self.hd).transpose(1, 2)  # [B, H, N, hd]

    def forward(self, x, h_adapter, h_task, task_mask=None):
        B, K, D = x.shape
        r = torch.tanh(self.gating_factor)
        q = apply_rope(self._split(self.q_proj(x)), self.rope_base)
        ks = apply_rope(self._split(self.k_self(x)), self.rope_base)
        ka = apply_rope(self._split(self.k_adapter(h_adapter)), self.rope_base)
        kt = apply_rope(self._split(self.k_task(h_task)), self.rope_base)
        vs, va, vt = self._split(self.v_self(x)), self._split(self.v_adapter(h_adapter)), self._split(self.v_task(h_task))
        scale = 1.0 / math.sqrt(self.hd)
        s_self = q @ ks.transpose(-1, -2)
        s_adp = q @ ka.transpose(-1, -2)
        s_task = r * (q @ kt.transpose(-1, -2))  # the gate scales the raw-feature logits
        if task_mask is not None:
            s_task = s_task.masked_fill(~task_mask[:, None, None, :], float("-inf"))
        scores = torch.cat([s_self, s_adp, s_task], dim=-1) * scale
        attn = scores.softmax(dim=-1)  # one joint softmax over all keys
        out = attn @ torch.cat([vs, va, vt], dim=2)
        out = self.o_proj(out.transpose(1, 2).reshape(B, K, D))
        return self.ffn(out + x)


class BridgeAttentionHead(ActionHead):
    def __init__(
        self,
        vlm_dim: int,
        num_layers: int,
        chunk_size: int = 8,
        action_dim: int = 7,
        hidden_dim: int | None = None,
        num_heads: int = 4,
        rope_base: float = 10000.0,
    ):
        super().__init__()
        self.chunk_size, self.action_dim = int(chunk_size), int(action_dim)
        dim = int(hidden_dim or vlm_dim)  # VLA-Adapter: head width = LLM width
        self.num_layers = int(num_layers)
        self.latents = nn.Parameter(torch.randn(self.chunk_size, dim) * 0.02)
        self.input_norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, dim)
        self.blocks = nn.ModuleList(BridgeAttentionBlock(dim, vlm_dim, num_heads, rope_base) for _ in range(self.num_layers))
        self.out_norm = nn.LayerNorm(dim)
        self.fc2 = nn.Linear(dim, self.action_dim)

    def forward(self, ctx: HeadContext) -> torch.Tensor:
        if len(ctx.raw_states) != self.num_layers or len(ctx.query_states) != self.num_layers:
            raise ValueError(
                f"bridge_attention has {self.num_layers} blocks but got {len(ctx.raw_states)} raw / "
                f"{len(ctx.query_states)} query layers: one block per decoder layer")
        B = ctx.batch_size
        x = F.relu(self.fc1(self.input_norm(self.latents))).unsqueeze(0).expand(B, -1, -1)
        for i, block in enumerate(self.blocks):
            h_adp = torch.cat([ctx.query_states[i], ctx.proprio.to(ctx.query_states[i].dtype)], dim=1)
            x = block(x, h_adp, ctx.raw_states[i], ctx.raw_mask)
        return self.fc2(self.out_norm(x))

    def loss(self, ctx: HeadContext, actions: torch.Tensor, is_pad: torch.Tensor | None = None) -> HeadLoss:
        self.check_targets(actions)
        pred = self.forward(ctx)
        err = (pred - actions).abs()
        loss = masked_mean(err, is_pad)
        with torch.no_grad():
            metrics = {"l1_step0": err[:, 0].mean(), "l1_gripper": err[..., -1].mean()}
        return HeadLoss(loss=loss, metrics=metrics)

    @torch.no_grad()
    def predict(self, ctx: HeadContext) -> torch.Tensor:
        return self.forward(ctx)
