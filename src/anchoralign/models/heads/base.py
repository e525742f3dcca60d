"""What every action head reads and returns.

The policy runs the backbone once and hands each head the same `HeadContext`: per-layer
raw VLM states (vision positions), per-layer action-query states (the appended
positions), the final-norm token states with their mask (for cross-attention heads) and
the projected proprio. Each head defines its own `L_action` in `loss(...)` and its own
sampler in `predict(...)`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn


@dataclass
class HeadContext:
    raw_states: tuple[torch.Tensor, ...]  # per decoder layer [B, Nr, d]: raw VLM features (vision positions)
    raw_mask: torch.Tensor | None  # [B, Nr] bool (True = real token) or None when all are real
    query_states: tuple[torch.Tensor, ...]  # per decoder layer [B, Q, d]: states at the appended action queries
    tokens: torch.Tensor  # [B, T, d] final-norm states of the whole sequence
    tokens_mask: torch.Tensor  # [B, T] bool, True on non-padding positions
    proprio: torch.Tensor  # [B, 1, d] output of the policy's proprio projector
    # [B, 5] the policy's target locator's answer (models/grounding.py), None without one; the
    # head reads it through `proprio` (added there), this copy is for its loss and logs
    grounding: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.tokens.shape[0]


@dataclass
class HeadLoss:
    loss: torch.Tensor  # scalar L_action
    metrics: dict[str, torch.Tensor] = field(default_factory=dict)  # detached extras to log


def masked_mean(err: torch.Tensor, is_pad: torch.Tensor | None) -> torch.Tensor:
    """Mean of a [B, K, D] error over the steps that are not padding.

    Chunks are clamped at the episode end with `is_pad`; those steps are not demonstrations
    of what to do, so they do not supervise the head."""
    if is_pad is None:
        return err.mean()
    w = (~is_pad.bool()).to(err.dtype).unsqueeze(-1).expand_as(err)
    return (err * w).sum() / w.sum().clamp_min(1.0)


class ActionHead(nn.Module):
    """Base class: `loss` (training) and `predict` (inference) on a `HeadContext`."""

    chunk_size: int
    action_dim: int

    def loss(self, ctx: HeadContext, actions: torch.Tensor, is_pad: torch.Tensor | None = None) -> HeadLoss:
        raise NotImplementedError

    def predict(self, ctx: HeadContext) -> torch.Tensor:
        """[B, K, action_dim] normalised actions."""
        raise NotImplementedError

    def check_targets(self, actions: torch.Tensor) -> None:
        if actions.ndim != 3 or tuple(actions.shape[1:]) != (self.chunk_size, self.action_dim):
            raise ValueError(
                f"{type(self).__name__}: action targets have shape {tuple(actions.shape)}, expected "
                f"[B, {self.chunk_size}, {self.action_dim}]: set action_head.chunk_size to the data's chunk size")


def rope_cos_sin(n: int, head_dim: int, base: float, device, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotary tables (rotate-half layout) for positions 0..n-1."""
    inv = 1.0 / (base ** (torch.arange(0, head_dim, 2, device=device, dtype=torch.float32) / head_dim))
    t = torch.arange(n, device=device, dtype=torch.float32)
    freqs = torch.outer(t, inv)
    emb = torch.cat([freqs, freqs], dim=-1)
    return emb.cos().to(dtype), emb.sin().to(dtype)


def apply_rope(x: torch.Tensor, base: float = 10000.0) -> torch.Tensor:
    """x: [B, H, N, hd]; rotates pairs (i, i + hd/2) by position index 0..N-1."""
    n, hd = x.shape[-2], x.shape[-1]
    cos, sin = rope_cos_sin(n, hd, base, x.device, x.dtype)
    x1, x2 = x[..., : hd // 2], x[..., hd // 2:]
    rot = torch.cat([-x2, x1], dim=-1)
    return x * cos + rot * sin
