"""FAST action tokens in the LM's vocabulary (Knowledge Insulation's discrete action path).

pi0-FAST maps FAST token i onto a fixed block of the LM's vocabulary (PaliGemma's last ids, rare
tokens it overwrites) and scores it with the LM head, one softmax over the whole vocabulary. Here
the block is appended: FAST token i is LM id V + i, where V is the LM head's vocabulary, and its
row of the output (and tied input) embedding is a new trainable vector. Why appended and not
overwritten: the shipped tiny VLM's vocabulary has 137 tokens, all of them used by the world's VQA and
prompts (co-training keeps answering with them), and FAST's alphabet alone needs 2*ceil(10*sqrt(16))+1
= 81 ids at K = 8; and under LoRA the LM head is frozen, so overwritten rows could not move toward
actions while appended rows can (pi0-FAST trains the whole model, overwritten rows included).

The rows start at the LM head's mean row plus noise at its per-feature spread (HF's mean-resizing of
new token embeddings), so a new token begins as likely as an average word, not dominating the softmax.

Sequence layout (models/policy.py): [prefix][action queries][FAST inputs]; FAST token j is predicted
at the position before it (the last query for j = 0), so under causal attention the action queries,
which the action head reads, never see the FAST tokens of their own chunk.
"""

from __future__ import annotations

import torch
from torch import nn


class ActionTokenRows(nn.Module):
    def __init__(self, num_tokens: int, lm_head: nn.Module):
        super().__init__()
        if int(num_tokens) < 1:
            raise ValueError(f"policy.action_tokens must be >= 1 for FAST rows, got {num_tokens}")
        w = lm_head.weight.detach().float()
        self.lm_vocab = int(w.shape[0])
        g = torch.Generator().manual_seed(0)
        init = w.mean(0) + torch.randn(int(num_tokens), w.shape[1], generator=g) * w.std(0)
        self.rows = nn.Parameter(init.to(lm_head.weight.dtype))

    @property
    def num_tokens(self) -> int:
        return int(self.rows.shape[0])

    def embed(self, fast_ids: torch.Tensor) -> torch.Tensor:
        """[B, E] FAST ids -> [B, E, d] input embeddings (tied with the output rows, as the LM ties its own)."""
        if fast_ids.numel() and (int(fast_ids.min()) < 0 or int(fast_ids.max()) >= self.num_tokens):
            raise ValueError(f"FAST ids must be in [0, {self.num_tokens}); got {int(fast_ids.min())}..{int(fast_ids.max())}: "
                             "the tokenizer's vocabulary is larger than policy.action_tokens")
        return self.rows[fast_ids]

    def logits(self, h: torch.Tensor, lm_head: nn.Module) -> torch.Tensor:
        """[..., d] -> [..., V + n]: the LM head's logits and the FAST rows', one softmax over both."""
        return torch.cat([lm_head(h), h @ self.rows.to(h.dtype).t()], dim=-1)

    def lm_id(self, fast_ids: torch.Tensor) -> torch.Tensor:
        return fast_ids + self.lm_vocab
