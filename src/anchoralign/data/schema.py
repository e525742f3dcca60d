"""The batch schema every data source produces and every model consumes (docs/design.md §3).

A reader yields `Sample`s (one time step with its action chunk, already normalised);
`collate` stacks them into a `Batch`. Cameras are ordered third-person first, then wrist.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Sequence

import torch

ACTION_DIM = 7
PROPRIO_DIM = 8
CAMERAS = ("front", "wrist")


@dataclass
class Sample:
    images: torch.Tensor  # [N_cam, 3, H, W] float32 in [0, 1]
    instruction: str
    proprio: torch.Tensor  # [8] float32, normalised
    actions: torch.Tensor  # [K, 7] float32, normalised (gripper in [0, 1], 1 = closed)
    action_is_pad: torch.Tensor  # [K] bool, True past the episode end
    episode_index: int
    frame_index: int


@dataclass
class Batch:
    images: torch.Tensor  # [B, N_cam, 3, H, W] float32 in [0, 1]
    instructions: list[str]
    proprio: torch.Tensor  # [B, 8]
    actions: torch.Tensor  # [B, K, 7]
    action_is_pad: torch.Tensor  # [B, K] bool
    episode_index: torch.Tensor  # [B] long
    frame_index: torch.Tensor  # [B] long

    def __len__(self) -> int:
        return self.images.shape[0]

    @property
    def chunk_size(self) -> int:
        return self.actions.shape[1]

    def to(self, device: torch.device | str) -> "Batch":
        kw = {}
        for f in fields(self):
            v = getattr(self, f.name)
            kw[f.name] = v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v
        return Batch(**kw)


def collate(samples: Sequence[Sample]) -> Batch:
    return Batch(
        images=torch.stack([s.images for s in samples]),
        instructions=[s.instruction for s in samples],
        proprio=torch.stack([s.proprio for s in samples]),
        actions=torch.stack([s.actions for s in samples]),
        action_is_pad=torch.stack([s.action_is_pad for s in samples]),
        episode_index=torch.tensor([s.episode_index for s in samples], dtype=torch.long),
        frame_index=torch.tensor([s.frame_index for s in samples], dtype=torch.long),
    )
