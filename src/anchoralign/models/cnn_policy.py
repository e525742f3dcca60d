"""The no-VLM baseline: a from-scratch FiLM CNN with spatial-softmax keypoints (`+experiment=cnn_baseline`).

The Diffusion-Policy / robomimic recipe for pixel policies learned from ~100-200 demos, at the size
of the embedded world: per camera a stride-2 CNN with GroupNorm (64 px -> 8x8 maps with three
blocks), each block FiLM-modulated by the instruction, spatial-softmax keypoints read out as their
expected (x, y), and an MLP from the cameras' keypoints and the proprio to the K-action chunk,
trained with the VLA's masked L1 in the normalised action space. There is no language model: the
instruction is a bag of its words, the sum of learned embeddings over the training instructions'
vocabulary (`CNNPolicyConfig.vocabulary`); a word outside it (the held-out "pink") reads as
`<unk>`, which is the point of the semantic suite for this arm. FiLM starts at zero, so training
starts unconditioned.

It is the paper's "no VLM" row: its success against the VLA arms says what the pretrained VLM is
worth with this many demos. It acts through `VLARolloutPolicy` (the VLA's rollout path: centre
crop, de-normalisation, gripper threshold, chunks) and is saved and loaded by the one artefact
loader (models/artefact.py: `policy.json` names the format and this config; nothing is executed).
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from anchoralign.data.schema import ACTION_DIM, CAMERAS, PROPRIO_DIM
from anchoralign.models.heads.base import masked_mean

UNK = "<unk>"
POOLS = ("spatial_softmax", "flatten")


def instruction_words(instruction: str) -> list[str]:
    """Lower-cased alphabetic words ("Pick up the red mug." -> pick, up, the, red, mug)."""
    return re.findall(r"[a-z]+", instruction.lower())


def build_vocabulary(instructions: Iterable[str]) -> tuple[str, ...]:
    """The sorted words of `instructions` (the training episodes'), which the FiLM embeds."""
    return tuple(sorted({w for s in instructions for w in instruction_words(s)}))


@dataclass
class CNNPolicyConfig:
    """The architecture; `chunk_size`, `num_cameras`, `image_size` and `vocabulary` come from the data."""

    chunk_size: int = 8
    num_cameras: int = len(CAMERAS)
    image_size: int = 64
    channels: Sequence[int] = (32, 64, 128)  # one stride-2 block each: 64 px -> 8x8 maps
    pool: str = "spatial_softmax"  # spatial_softmax (keypoints) | flatten (the maps as they are)
    keypoints: int = 32  # spatial-softmax channels per camera
    groups: int = 8  # GroupNorm groups (batch statistics are what a 64-sample batch of 200 demos cannot afford)
    width: int = 512  # the MLP's hidden width
    proprio_dim: int = PROPRIO_DIM
    action_dim: int = ACTION_DIM
    vocabulary: Sequence[str] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        self.channels = tuple(int(c) for c in self.channels)
        self.vocabulary = tuple(str(w) for w in self.vocabulary)
        if self.pool not in POOLS:
            raise ValueError(f"cnn_policy.pool must be one of {POOLS}, got {self.pool!r}")
        for name in ("chunk_size", "num_cameras", "image_size", "keypoints", "groups", "width", "proprio_dim",
                     "action_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"cnn_policy.{name} must be >= 1, got {getattr(self, name)}")
        if not self.channels:
            raise ValueError("cnn_policy.channels must name at least one block")
        bad = [c for c in self.channels if c % int(self.groups)]
        if bad:
            raise ValueError(f"cnn_policy.channels {list(self.channels)}: each must be divisible by groups={self.groups}")
        if int(self.image_size) % 2 ** len(self.channels):
            raise ValueError(f"image_size {self.image_size} must be divisible by 2^{len(self.channels)} "
                             f"(one stride-2 block per entry of cnn_policy.channels); set data.image_size")
        if UNK in self.vocabulary:
            raise ValueError(f"the vocabulary may not contain {UNK!r} (it is the unknown-word id)")

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"], d["vocabulary"] = list(self.channels), list(self.vocabulary)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "CNNPolicyConfig":
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown cnn_policy fields {sorted(unknown)}; known: {sorted(cls.__dataclass_fields__)}")
        return cls(**dict(d))


class FiLMCNNPolicy(nn.Module):
    """images [B, N, 3, H, W] in [0, 1], instructions, normalised proprio [B, P] -> normalised chunk [B, K, A]."""

    def __init__(self, config: CNNPolicyConfig):
        super().__init__()
        c = self.config = config
        self.chunk_size = int(c.chunk_size)
        self.action_dim = int(c.action_dim)
        self.num_cameras = int(c.num_cameras)
        self.word_ids = {w: i + 1 for i, w in enumerate(c.vocabulary)}  # 0 = <unk>
        ins = (3, *c.channels[:-1])
        self.convs = nn.ModuleList(nn.Conv2d(i, o, 3, stride=2, padding=1) for i, o in zip(ins, c.channels))
        self.norms = nn.ModuleList(nn.GroupNorm(int(c.groups), ch) for ch in c.channels)
        self.splits = [ch for ch in c.channels for _ in range(2)]  # (scale, shift) per block
        # summed, not averaged: a target word moves the FiLM as a one-hot target embedding would, not at
        # 1/11 of it in an 11-word instruction (the template's shared words sum to a learnt constant)
        self.words = nn.EmbeddingBag(len(c.vocabulary) + 1, sum(self.splits), mode="sum")
        nn.init.zeros_(self.words.weight)  # FiLM starts as the identity
        self.camera = nn.Parameter(torch.zeros(self.num_cameras, c.channels[-1], 1, 1))
        side = int(c.image_size) // 2 ** len(c.channels)
        if c.pool == "spatial_softmax":
            self.keypoints = nn.Conv2d(c.channels[-1], int(c.keypoints), 1)
            features = self.num_cameras * int(c.keypoints) * 2
        else:
            self.keypoints = None
            features = self.num_cameras * c.channels[-1] * side * side
        self.mlp = nn.Sequential(nn.Linear(features + int(c.proprio_dim), c.width), nn.GELU(),
                                 nn.Linear(c.width, c.width), nn.GELU(),
                                 nn.Linear(c.width, self.chunk_size * self.action_dim))

    def encode_instructions(self, instructions: Sequence[str], device: torch.device) -> torch.Tensor:
        """[B, sum(splits)]: the summed embeddings of each instruction's words (unknown ones as <unk>)."""
        ids, offsets = [], []
        for s in instructions:
            offsets.append(len(ids))
            ids.extend(self.word_ids.get(w, 0) for w in instruction_words(s) or [UNK])
        return self.words(torch.tensor(ids, dtype=torch.long, device=device),
                          torch.tensor(offsets, dtype=torch.long, device=device))

    def forward(self, images: torch.Tensor, instructions: Sequence[str], proprio: torch.Tensor) -> torch.Tensor:
        b, n = images.shape[:2]
        if n != self.num_cameras or images.shape[-1] != int(self.config.image_size):
            raise ValueError(f"images {tuple(images.shape)}: this policy takes {self.num_cameras} cameras at "
                             f"{self.config.image_size} px")
        film = self.encode_instructions(instructions, images.device).repeat_interleave(n, 0).split(self.splits, 1)
        x = images.flatten(0, 1)
        for k, (conv, norm) in enumerate(zip(self.convs, self.norms)):
            scale, shift = film[2 * k][:, :, None, None], film[2 * k + 1][:, :, None, None]
            x = F.gelu(norm(conv(x)) * (1 + scale) + shift)
        x = x.view(b, n, *x.shape[1:]) + self.camera
        if self.keypoints is not None:
            x = spatial_softmax(self.keypoints(x.flatten(0, 1)))
        return self.mlp(torch.cat([x.reshape(b, -1), proprio], 1)).view(b, self.chunk_size, self.action_dim)

    def predict_actions(self, images, instructions, proprio) -> torch.Tensor:
        return self(images, instructions, proprio)

    def loss(self, batch) -> torch.Tensor:
        """The Bridge Attention head's masked L1: mean over the chunk's real (not padded) steps."""
        pred = self(batch.images, batch.instructions, batch.proprio)
        return masked_mean((pred - batch.actions).abs(), batch.action_is_pad)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]


def spatial_softmax(maps: torch.Tensor) -> torch.Tensor:
    """[N, C, H, W] -> [N, C, 2]: each channel's softmax over the map, as its expected (x, y) in [-1, 1]
    (robomimic's SpatialSoftmax without its learned temperature: the 1x1 conv before it sets the scale)."""
    n, c, h, w = maps.shape
    p = maps.flatten(2).softmax(-1).view(n, c, h, w)
    ys = torch.linspace(-1, 1, h, device=maps.device, dtype=maps.dtype)
    xs = torch.linspace(-1, 1, w, device=maps.device, dtype=maps.dtype)
    return torch.stack([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], -1)
