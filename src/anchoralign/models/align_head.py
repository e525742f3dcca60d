"""The Language-Action Alignment head: a learned d×d W_proj, then the frozen LM head.

logits = W_lm · W_proj · h_pre (paper Sec. "Language-Action Alignment", appendix
"Language-Action Alignment Head": d² + d parameters, i.e. with bias). W_proj starts as
the identity (the paper does not state its init): at step 0 the logits are exactly the
pretrained LM's reading of the pre-action state, which is what "stay readable by the frozen
language head" starts from. The LM head's weight is used detached, so no gradient ever
reaches it, even when it is tied to trainable input embeddings.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class AlignHead(nn.Module):
    def __init__(self, hidden_size: int, identity_init: bool = True):
        super().__init__()
        self.proj = nn.Linear(hidden_size, hidden_size)
        if identity_init:
            with torch.no_grad():
                self.proj.weight.copy_(torch.eye(hidden_size))
                self.proj.bias.zero_()

    def forward(self, h_pre: torch.Tensor, lm_head: nn.Module) -> torch.Tensor:
        """h_pre: [B, d] -> logits [B, |V|]."""
        z = self.proj(h_pre)
        weight = getattr(lm_head, "weight", None)
        if isinstance(weight, torch.Tensor):
            bias = getattr(lm_head, "bias", None)
            return F.linear(z, weight.detach(), None if bias is None else bias.detach())
        # An LM head that is not a plain linear layer: its parameters must be frozen by the caller.
        return lm_head(z)
