"""OFT-style parallel decoding head, as StarVLA's QwenOFT (docs/design.md §6.5).

The final-norm states (what the LM head reads) of the last K appended action queries are decoded in parallel, one
action per token, by an MLP-ResNet: LN -> Linear -> ReLU -> n x [x + ReLU(Linear(LN(x)))]
-> LN -> Linear (StarVLA: 2 blocks, hidden 2·d). L1 loss. StarVLA feeds no state to this
head by default; here the projected proprio is added to every token so all three heads
see the same inputs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from anchoralign.models.heads.base import ActionHead, HeadContext, HeadLoss, masked_mean


class OFTMLPHead(ActionHead):
    def __init__(
        self,
        vlm_dim: int,
        chunk_size: int = 8,
        action_dim: int = 7,
        hidden_dim: int | None = None,
        num_blocks: int = 2,
        use_proprio: bool = True,
    ):
        super().__init__()
        self.chunk_size, self.action_dim = int(chunk_size), int(action_dim)
        h = int(hidden_dim or 2 * vlm_dim)
        self.use_proprio = bool(use_proprio)
        self.proprio_proj = nn.Linear(vlm_dim, vlm_dim) if self.use_proprio else None
        self.in_norm = nn.LayerNorm(vlm_dim)
        self.fc_in = nn.Linear(vlm_dim, h)
        self.res = nn.ModuleList(nn.Sequential(nn.LayerNorm(h), nn.Linear(h, h)) for _ in range(int(num_blocks)))
        self.out_norm = nn.LayerNorm(h)
        self.fc_out = nn.Linear(h, self.action_dim)

    def forward(self, ctx: HeadContext) -> torch.Tensor:
        q = ctx.query_states[-1] if ctx.query_states else None
        if q is None or q.shape[1] < self.chunk_size:
            n = 0 if q is None else q.shape[1]
            raise ValueError(f"oft_mlp decodes one action per query token: needs >= {self.chunk_size} action queries, "
                             f"got {n} (set policy.num_action_queries >= action_head.chunk_size)")
        # Appended positions are the last Q of the sequence (left padding); read their final-norm states.
        x = ctx.tokens[:, -self.chunk_size:]
        if self.proprio_proj is not None:
            x = x + self.proprio_proj(ctx.proprio)
        x = F.relu(self.fc_in(self.in_norm(x)))
        for blk in self.res:
            x = x + F.relu(blk(x))
        return self.fc_out(self.out_norm(x))

    def loss(self, ctx: HeadContext, actions: torch.Tensor, is_pad: torch.Tensor | None = None) -> HeadLoss:
        self.check_targets(actions)
        err = (self.forward(ctx) - actions).abs()
        return HeadLoss(loss=masked_mean(err, is_pad), metrics={"l1_step0": err[:, 0].mean().detach()})

    @torch.no_grad()
    def predict(self, ctx: HeadContext) -> torch.Tensor:
        return self.forward(ctx)
