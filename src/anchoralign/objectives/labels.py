"""Motion-direction labels from action chunks (paper Sec. "Language Label Construction").

Three steps, no human annotation: average the chunk's translation over its (non-pad)
steps, drop near-stationary samples (``||v̄||_2 < τ``), then take the dominant axis
(ties broken x > y > z) and let its sign pick the word. Labels are built from the
normalised action targets the model trains on (docs/design.md §4).
"""

from __future__ import annotations

import torch

# Class order is a project convention (docs/design.md, "The method"); ablation maps index into it.
from anchoralign.sim.tabletop.vocabulary import DIRECTION_WORDS  # noqa: F401 - re-exported: objectives.DIRECTION_WORDS
IGNORE_INDEX = -100
DEFAULT_TAU = 0.15


def check_tau(tau: float) -> float:
    tau = float(tau)
    if not tau > 0:
        raise ValueError(
            f"direction-label threshold tau must be > 0 (got {tau}); the paper uses tau=0.15 on the "
            "norm of the chunk's mean translation (set objective.tau=0.15)")
    return tau


def direction_labels(actions: torch.Tensor, tau: float = DEFAULT_TAU, is_pad: torch.Tensor | None = None) -> torch.Tensor:
    """Direction class ids for a batch of action chunks.

    actions: ``[B, K, 7]`` (only the first three components, the translation, are read).
    is_pad:  optional ``[B, K]`` bool; True steps are left out of the mean.
    Returns ``[B]`` long: 0..5 in the order of ``DIRECTION_WORDS`` (forward, backward, left,
    right, up, down), ``-100`` where the mean translation's norm is below ``tau`` or the
    chunk has no valid step.
    """
    tau = check_tau(tau)
    if actions.ndim != 3 or actions.shape[-1] < 3:
        raise ValueError(f"actions must be [B, K, >=3] (got shape {tuple(actions.shape)})")
    trans = actions[..., :3].float()
    B, K = trans.shape[:2]
    if is_pad is None:
        valid = torch.ones(B, K, dtype=torch.bool, device=trans.device)
    else:
        if tuple(is_pad.shape) != (B, K):
            raise ValueError(f"is_pad must be [B, K] = {(B, K)} (got {tuple(is_pad.shape)})")
        valid = ~is_pad.bool()
    w = valid.to(trans.dtype).unsqueeze(-1)
    count = w.sum(dim=1)  # [B, 1]
    mean = (trans * w).sum(dim=1) / count.clamp_min(1.0)  # [B, 3]
    # torch.argmax returns the first maximal index, which is exactly the x > y > z tie priority.
    axis = mean.abs().argmax(dim=-1)  # [B]
    sign_neg = mean.gather(1, axis[:, None]).squeeze(1) < 0
    labels = axis * 2 + sign_neg.long()
    stationary = mean.norm(dim=-1) < tau
    empty = count.squeeze(-1) == 0
    return torch.where(stationary | empty, torch.full_like(labels, IGNORE_INDEX), labels)
