"""L_FAST: next-token cross-entropy of each action chunk's FAST tokens through the LM head (KI).

Targets per chunk: its FAST ids mapped into the LM vocabulary (models/action_tokens.py), then the
LM's end-of-turn token, so a sampled sequence knows where the chunk ends (pi0-FAST ends its action
string the same way). Inputs for teacher forcing are the FAST ids without the end token; chunks of
one batch differ in length, so shorter ones are padded (inputs with id 0, targets ignored).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F

IGNORE = -100


@dataclass
class TokenTargets:
    inputs: torch.Tensor  # [B, E] FAST ids fed after the action queries (0 past a chunk's end)
    targets: torch.Tensor  # [B, E + 1] LM ids to predict, IGNORE on padding
    lengths: torch.Tensor  # [B] FAST tokens per chunk (end token not counted)


@dataclass
class TokenLoss:
    loss: torch.Tensor
    accuracy: torch.Tensor  # greedy next-token accuracy over the scored positions
    tokens_per_chunk: torch.Tensor  # mean FAST tokens per chunk in this batch


def token_targets(fast_ids: Sequence[Sequence[int]], lm_vocab: int, end_id: int, device=None) -> TokenTargets:
    """Padded teacher-forcing inputs and targets from per-chunk FAST ids (see the module doc)."""
    if not fast_ids:
        raise ValueError("no chunks to build FAST targets from")
    lengths = [len(x) for x in fast_ids]
    if min(lengths) < 1:
        raise ValueError("a chunk encoded to 0 FAST tokens; the tokenizer is broken")
    E = max(lengths)
    inputs = torch.zeros(len(fast_ids), E, dtype=torch.long)
    targets = torch.full((len(fast_ids), E + 1), IGNORE, dtype=torch.long)
    for i, ids in enumerate(fast_ids):
        t = torch.as_tensor(list(ids), dtype=torch.long)
        inputs[i, : len(t)] = t
        targets[i, : len(t)] = t + int(lm_vocab)
        targets[i, len(t)] = int(end_id)
    return TokenTargets(inputs.to(device), targets.to(device), torch.tensor(lengths, device=device))


def action_token_loss(logits: torch.Tensor, targets: torch.Tensor) -> TokenLoss:
    """Mean CE over every non-padded target of [B, E + 1, V + n] logits."""
    if logits.shape[:2] != targets.shape:
        raise ValueError(f"FAST logits {tuple(logits.shape)} do not match targets {tuple(targets.shape)}")
    logits = logits.float()
    loss = F.cross_entropy(logits.flatten(0, 1), targets.flatten(), ignore_index=IGNORE)
    keep = targets != IGNORE
    acc = (logits.argmax(-1)[keep] == targets[keep]).float().mean()
    # every chunk has exactly one end token among its targets
    return TokenLoss(loss, acc.detach(), (keep.sum(1) - 1).float().mean().detach())
