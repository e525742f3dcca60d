"""The target locator: where the instructed object and the plate are, read from the VLM's states.

Why it exists (docs/design.md §6.9): BC handed the true target and plate positions succeeds 80 %
on `tabletop` from the 100 embedded demos, and loses most of that when the positions are off by a
few centimetres (`experiments/privileged_bc.py --noise-cm`). A head that must find the target from
those same 100 demos sees ~90 layouts, and learns them by heart (`experiments/grounding_probe.py`:
a readout of the frozen VLM's states trained on the demo frames is 14 cm off on held-out episodes,
the error of guessing the table's middle). Layouts without demos cost a reset of the simulator, and
the simulator knows where everything is; so the locator learns *where* from thousands of rendered
scenes (the head warm-up renders them, training/head_warmup.py), and the action head reads its
answer beside the proprio, as the privileged controller reads the true positions.

How it reads (a pointing readout, not a regression over the whole image): every vision token scores
how well it matches a code made from the instruction (the mean of the prompt's token embeddings, the
LM's own input), and predicts its own object's table position; the target is the score-weighted mean
of those positions, the plate likewise with an instruction-free score. Nothing in it can name a
layout, so what it learns holds for unseen ones (`experiments/grounding_probe.py`: 2.6-2.8 cm on
held-out rendered scenes from 2,700 training scenes; a readout by attention pooling learnt the
layouts instead). The code reads the instruction alone on purpose: made from the action queries'
states, which have also seen the image, it sometimes learnt the layouts again (3.6 cm in one run,
11 cm in another with another initialisation).

Which tokens and when (docs/design.md §6.9): the front camera's only (`camera`: it is fixed to the
table; a wrist token's table position depends on the arm's pose), and by default once per episode,
on its first observation (`read_at: first`): mid-episode the arm hides the target from the front
camera and the answer was 9-11 cm off (experiments/README.md, "locator_reads").

Units: GROUNDING_FEATURES in world metres times GROUNDING_SCALE (decimetres: the table spans about
±0.3 m, heights 3-8 cm), so the regression targets are of order one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

GROUNDING_FEATURES = ("target_x", "target_y", "target_height", "plate_x", "plate_y")
GROUNDING_SCALE = 10.0


READ_AT = ("first", "every")


@dataclass(frozen=True)
class LocatorConfig:
    # decoder layer(s) whose vision states are pointed at, concatenated per token (0: the first, the
    # towers' features barely mixed). [0, 1] pointed 0.1 cm closer from 7,200 scenes, and learnt the
    # layouts (11.7 cm held out) from the default's 2,700: layer 1's tokens have seen the whole image.
    token_layer: int | tuple[int, ...] = 0
    width: int = 64
    # the camera whose vision tokens are pointed at (index into the backbone's cameras; null: all). The
    # front camera is fixed to the table, so where a token sits says where its object is; the wrist
    # camera moves with the arm, and its tokens cannot say that without the arm's pose.
    camera: int | None = 0
    # when the policy reads the locator: "first" = on the episode's first observation, kept for the
    # whole episode (rollouts latch it between resets, demo frames read their episode's first frame);
    # "every" = on every observation. Mid-episode the arm hides the target from the front camera.
    read_at: str = "first"

    @property
    def layers(self) -> tuple[int, ...]:
        t = self.token_layer
        return (int(t),) if isinstance(t, int) else tuple(int(v) for v in t)

    def __post_init__(self):
        if not isinstance(self.token_layer, int):  # a list from YAML/JSON: kept hashable and comparable
            object.__setattr__(self, "token_layer", tuple(int(v) for v in self.token_layer))
            if not self.token_layer or len(set(self.token_layer)) != len(self.token_layer):
                raise ValueError(f"policy.locator.token_layer: a layer or a list of distinct layers, got {list(self.token_layer)}")
        if int(self.width) < 1:
            raise ValueError(f"policy.locator.width must be >= 1, got {self.width}")
        if self.read_at not in READ_AT:
            raise ValueError(f"policy.locator.read_at must be one of {READ_AT}, got {self.read_at!r}")
        if self.camera is not None and int(self.camera) < 0:
            raise ValueError(f"policy.locator.camera must be a camera index >= 0 or null (all), got {self.camera}")


def instruction_code(inputs_embeds: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
    """[B, d] the mean input embedding of the prompt's text tokens: the instruction, and nothing of the image."""
    m = text_mask.to(inputs_embeds.dtype).unsqueeze(-1)
    return (inputs_embeds * m).sum(1) / m.sum(1).clamp_min(1.0)


class TargetLocator(nn.Module):
    """(vision states [B, N, d], instruction code [B, d]) -> [B, 5] GROUNDING_FEATURES (scaled)."""

    def __init__(self, hidden_size: int, num_layers: int, cfg: LocatorConfig, num_cameras: int = 1):
        super().__init__()
        for v in cfg.layers:
            if not -num_layers <= v < num_layers:
                raise ValueError(f"policy.locator.token_layer={v} is not a decoder layer of this backbone "
                                 f"({num_layers} layers: 0..{num_layers - 1}, or negative from the end)")
        if cfg.camera is not None and not int(cfg.camera) < int(num_cameras):
            raise ValueError(f"policy.locator.camera={cfg.camera} but the backbone has {num_cameras} camera(s): "
                             f"use 0..{num_cameras - 1}, or null for all")
        self.cfg = cfg
        self.num_cameras = int(num_cameras)
        d, w = int(hidden_size), int(cfg.width)
        dv = d * len(cfg.layers)  # a token's states from each pointed-at layer, side by side
        self.norm = nn.LayerNorm(dv)
        self.key = nn.Linear(dv, w)
        # no LayerNorm on the code's input: the mean embedding's scale and offset carry the words
        # (a LayerNorm there cost 2.8 -> 11 cm held out, measured on action-query states)
        self.code = nn.Sequential(nn.Linear(d, w), nn.GELU(), nn.Linear(w, w))
        self.plate_score = nn.Linear(dv, 1)
        self.position = nn.Sequential(nn.Linear(dv, w), nn.GELU(), nn.Linear(w, 2))
        self.height = nn.Sequential(nn.Linear(d, w), nn.GELU(), nn.Linear(w, 1))

    def forward(self, vision: torch.Tensor, instruction: torch.Tensor, vision_mask: torch.Tensor | None = None) -> torch.Tensor:
        """`vision`: every camera's vision tokens, camera-major (the policy's `raw_features: vision`), each
        token's states from the config's layers concatenated (`read` and `CachedContexts.locator_inputs` do it)."""
        if self.cfg.camera is not None:
            n = vision.shape[1] // self.num_cameras
            if n * self.num_cameras != vision.shape[1]:
                raise ValueError(f"the locator got {vision.shape[1]} vision tokens, not a multiple of the "
                                 f"{self.num_cameras} cameras: it needs policy.raw_features=vision")
            sl = slice(int(self.cfg.camera) * n, (int(self.cfg.camera) + 1) * n)
            vision = vision[:, sl]
            vision_mask = None if vision_mask is None else vision_mask[:, sl]
        v = self.norm(vision.float())
        c = instruction.float()
        score = torch.einsum("bnw,bw->bn", self.key(v), self.code(c)) / self.key.out_features ** 0.5
        plate = self.plate_score(v)[..., 0]
        if vision_mask is not None:
            score = score.masked_fill(~vision_mask, float("-inf"))
            plate = plate.masked_fill(~vision_mask, float("-inf"))
        pos = self.position(v)  # [B, N, 2]: the table x/y of the object this token shows
        target = torch.einsum("bn,bnk->bk", score.softmax(-1), pos)
        plate_xy = torch.einsum("bn,bnk->bk", plate.softmax(-1), pos)
        return torch.cat([target, self.height(c), plate_xy], dim=1)

    def read(self, raw_states, instruction: torch.Tensor, raw_mask=None) -> torch.Tensor:
        """From per-layer vision states (a HeadContext's tuple, or a cache's [N, L, ...] stack unbound on dim 1)."""
        return self.forward(torch.cat([raw_states[v] for v in self.cfg.layers], -1), instruction, raw_mask)


def locator_loss(pred: torch.Tensor, target_m: torch.Tensor) -> torch.Tensor:
    """Smooth L1 (beta 0.1 in scaled units = 1 cm) against targets in world metres."""
    return nn.functional.smooth_l1_loss(pred, target_m.to(pred.dtype) * GROUNDING_SCALE, beta=0.1)


def locator_errors_cm(pred: torch.Tensor, target_m: torch.Tensor) -> dict[str, float]:
    """Mean distance of the target's and the plate's x/y, and mean height error, in centimetres."""
    e = (pred.detach().float() / GROUNDING_SCALE - target_m.float()) * 100
    return {"target_xy_cm": float(e[:, :2].norm(dim=1).mean()), "target_height_cm": float(e[:, 2].abs().mean()),
            "plate_xy_cm": float(e[:, 3:].norm(dim=1).mean())}


def first_frame_table(episode: torch.Tensor, frame: torch.Tensor, answers: torch.Tensor) -> torch.Tensor:
    """[max episode + 1, 5] each episode's answer on its first frame (frame 0); NaN rows for episodes not
    among these frames. What a policy with `read_at: first` acts on for every frame of that episode."""
    first = (frame == 0).nonzero().flatten()
    n = int(episode.max()) + 1 if len(episode) else 0
    table = torch.full((n, answers.shape[1]), float("nan"))
    table[episode[first]] = answers[first].float()
    return table


def per_episode(table: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
    """[B, 5] the table's rows for these episodes; an error names the episodes it lacks."""
    ep = episode.long().cpu()
    bad = (ep < 0) | (ep >= table.shape[0])
    rows = table[ep.clamp(0, max(0, table.shape[0] - 1))] if table.shape[0] else torch.full((len(ep), 5), float("nan"))
    bad = bad | rows.isnan().any(1)
    if bool(bad.any()):
        raise KeyError(f"no first-frame locator answer for episodes {sorted(set(ep[bad].tolist()))[:8]}: the table "
                       "holds the train/val episodes of the run that made it (policy.locator.read_at=first)")
    return rows
