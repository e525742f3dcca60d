"""L_action: whatever the action head defines (L1 for regression heads, L2 on the velocity for
flow matching), on the normalised chunk, padding steps left out."""

from __future__ import annotations

import torch

from anchoralign.models.heads.base import ActionHead, HeadContext, HeadLoss


def action_loss(head: ActionHead, ctx: HeadContext, actions: torch.Tensor, is_pad: torch.Tensor | None) -> HeadLoss:
    return head.loss(ctx, actions, is_pad)
