"""L_align: cross-entropy of the align head's vocabulary logits against the class's target token.

Direction classes come from `labels.direction_labels`; the ablation table maps each class to
its target word (the real word, Shuffle's derangement or Scatter's meaningless word) and the
backbone's tokenizer maps the word to one token id. Stationary chunks carry -100 and are ignored.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from anchoralign.objectives.ablations import target_token_ids, target_words
from anchoralign.objectives.labels import IGNORE_INDEX, check_tau, direction_labels


@dataclass
class AlignResult:
    loss: torch.Tensor  # scalar (0 with no graph issue when every sample is ignored)
    accuracy: torch.Tensor  # argmax over the full vocabulary == target token, on labelled samples
    labelled_fraction: torch.Tensor  # share of the batch that is not stationary
    class_ids: torch.Tensor  # [B] direction classes, -100 where ignored


class AlignObjective(nn.Module):
    def __init__(self, token_id, ablation: str = "none", tau: float = 0.15):
        super().__init__()
        self.ablation = ablation
        self.words = target_words(ablation)
        self.tau = check_tau(tau)
        self.register_buffer("class_to_token", torch.tensor(target_token_ids(ablation, token_id), dtype=torch.long), persistent=False)

    def targets(self, actions: torch.Tensor, is_pad: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        cls = direction_labels(actions, self.tau, is_pad)
        tok = torch.where(cls >= 0, self.class_to_token.to(cls.device)[cls.clamp_min(0)], torch.full_like(cls, IGNORE_INDEX))
        return cls, tok

    def forward(self, logits: torch.Tensor, actions: torch.Tensor, is_pad: torch.Tensor | None = None) -> AlignResult:
        cls, tok = self.targets(actions, is_pad)
        keep = tok != IGNORE_INDEX
        if keep.any():
            loss = F.cross_entropy(logits.float(), tok, ignore_index=IGNORE_INDEX)
            acc = (logits.argmax(-1)[keep] == tok[keep]).float().mean()
        else:  # keep the graph connected so every rank/step sees the same parameters used
            loss = logits.sum() * 0.0
            acc = torch.zeros((), device=logits.device)
        return AlignResult(loss=loss, accuracy=acc.detach(), labelled_fraction=keep.float().mean(), class_ids=cls)
