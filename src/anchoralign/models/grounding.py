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

Token positions (`token_positions`): a token's features say little of where in the image it sits, so
a learnt x/y per token slot is added to what each token predicts (held out 2.34 -> 1.26 cm on the
front camera). The wrist refinement (`refine_camera`, docs/design.md §6.9): BC handed positions 1 cm
off succeeds 74 % where exact ones give 80 %. Once the gripper hovers near that answer, the target sits
in the wrist camera's view, a few tokens wide. `OffsetLocator` points at the wrist camera's tokens
the same way and predicts where the target is relative to the gripper, in the gripper's heading
frame (the wrist camera turns with the hand); it learns from rendered scenes with the arm placed
above the target by inverse kinematics (data/grounding.py). `refine_answer` then replaces the
answer's target x/y with gripper + offset while the gripper is within `refine_radius` of the
first answer and at a height in `refine_height`, and keeps the last such reading otherwise. Like
the first-frame reading it is episode state, applied the same way to the demo frames in training
(`episode_answers`) and to the observations of a rollout (models/rollout.py).

Units: GROUNDING_FEATURES in world metres times GROUNDING_SCALE (decimetres: the table spans about
±0.3 m, heights 3-8 cm), so the regression targets are of order one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import nn

GROUNDING_FEATURES = ("target_x", "target_y", "target_height", "plate_x", "plate_y")
# what `policy.locator.relative` adds to the head's reading of the answer (same units)
RELATIVE_FEATURES = ("target_x - gripper_x", "target_y - gripper_y", "plate_x - gripper_x", "plate_y - gripper_y")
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
    # a learned x/y per token slot, added to what each token predicts of its object's position (the
    # OffsetLocator always has it: on the wrist camera's tokens it took the held-out error 1.56 -> 0.80 cm;
    # the tokens' own features say little of where in the image they sit)
    token_positions: bool = False
    # the wrist refinement (module docstring): the camera whose tokens tell the target's offset from the
    # gripper (null: off); the gripper's distance (m, x/y) from the first answer and its height (m) above
    # the table top within which a reading replaces the answer's target x/y (the hover scenes' range)
    refine_camera: int | None = None
    refine_radius: float = 0.06
    refine_height: tuple[float, float] = (0.07, 0.14)
    # the head also reads the answer relative to the gripper: the target's and the plate's x/y minus the
    # gripper's (RELATIVE_FEATURES), the gripper's from the normalised proprio through the run's proprio
    # bounds (VLAPolicy.set_proprio_bounds). In rollouts of the absolute-only head, episodes that touched
    # the target but did not lift it closed the gripper 2.7 cm (median) from the head's own answer, itself
    # ~1 cm from the target: the head had to learn the subtraction from 90 training episodes.
    relative: bool = False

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
        object.__setattr__(self, "refine_height", tuple(float(v) for v in self.refine_height))
        if self.refine_camera is not None:
            lo, hi = self.refine_height if len(self.refine_height) == 2 else (1.0, 0.0)  # (1, 0): refused below
            if int(self.refine_camera) < 0 or self.refine_camera == self.camera or self.read_at != "first":
                raise ValueError(f"policy.locator.refine_camera={self.refine_camera} needs a camera index >= 0 other than "
                                 f"policy.locator.camera={self.camera}, and read_at=first (it refines the first answer), "
                                 f"got read_at={self.read_at!r}; set policy.locator.refine_camera=null to read at every step")
            if not self.refine_radius > 0 or not lo < hi:
                raise ValueError(f"policy.locator.refine_radius must be > 0 (m) and refine_height a range [lo, hi] (m above "
                                 f"the table top) with lo < hi; got {self.refine_radius}, {list(self.refine_height)}")

    @property
    def refines(self) -> bool:
        return self.refine_camera is not None


def instruction_code(inputs_embeds: torch.Tensor, text_mask: torch.Tensor) -> torch.Tensor:
    """[B, d] the mean input embedding of the prompt's text tokens: the instruction, and nothing of the image."""
    m = text_mask.to(inputs_embeds.dtype).unsqueeze(-1)
    return (inputs_embeds * m).sum(1) / m.sum(1).clamp_min(1.0)


class TargetLocator(nn.Module):
    """(vision states [B, N, d], instruction code [B, d]) -> [B, 5] GROUNDING_FEATURES (scaled)."""

    def __init__(self, hidden_size: int, num_layers: int, cfg: LocatorConfig, num_cameras: int = 1,
                 tokens_per_camera: int | None = None):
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
        self.token_xy = None
        if cfg.token_positions:
            if not tokens_per_camera:
                raise ValueError("policy.locator.token_positions and refine_camera need a backbone with a fixed number of "
                                 "vision tokens per camera (num_vision_tokens: the Prismatic family); this one has none: "
                                 "set policy.locator.token_positions=false policy.locator.refine_camera=null")
            n = int(tokens_per_camera) * (1 if cfg.camera is not None else self.num_cameras)
            self.token_xy = nn.Parameter(torch.zeros(n, 2))

    def forward(self, vision: torch.Tensor, instruction: torch.Tensor, vision_mask: torch.Tensor | None = None) -> torch.Tensor:
        """`vision`: every camera's vision tokens, camera-major (the policy's `raw_features: vision`), each
        token's states from the config's layers concatenated (`read` and `CachedContexts.locator_inputs` do it)."""
        v, target, pos, vision_mask = self._point(vision, instruction, vision_mask)
        plate = self.plate_score(v)[..., 0]
        if vision_mask is not None:
            plate = plate.masked_fill(~vision_mask, float("-inf"))
        plate_xy = torch.einsum("bn,bnk->bk", plate.softmax(-1), pos)
        return torch.cat([target, self.height(instruction.float()), plate_xy], dim=1)

    def _point(self, vision, instruction, vision_mask):
        """(normed tokens of the config's camera, the instruction-scored mean of their positions [B, 2],
        every token's position [B, N, 2], their mask)."""
        cam = self.cfg.camera
        if cam is not None:
            n = vision.shape[1] // self.num_cameras
            if n * self.num_cameras != vision.shape[1]:
                raise ValueError(f"the locator got {vision.shape[1]} vision tokens, not a multiple of the "
                                 f"{self.num_cameras} cameras: it needs policy.raw_features=vision")
            sl = slice(int(cam) * n, (int(cam) + 1) * n)
            vision = vision[:, sl]
            vision_mask = None if vision_mask is None else vision_mask[:, sl]
        v = self.norm(vision.float())
        score = torch.einsum("bnw,bw->bn", self.key(v), self.code(instruction.float())) / self.key.out_features ** 0.5
        if vision_mask is not None:
            score = score.masked_fill(~vision_mask, float("-inf"))
        pos = self.position(v)  # [B, N, 2]: the x/y of the object this token shows
        if self.token_xy is not None:
            if self.token_xy.shape[0] != pos.shape[1]:
                raise ValueError(f"the locator learnt positions for {self.token_xy.shape[0]} token slots, got {pos.shape[1]}")
            pos = pos + self.token_xy
        return v, torch.einsum("bn,bnk->bk", score.softmax(-1), pos), pos, vision_mask

    def read(self, raw_states, instruction: torch.Tensor, raw_mask=None) -> torch.Tensor:
        """From per-layer vision states (a HeadContext's tuple, or a cache's [N, L, ...] stack unbound on dim 1)."""
        return self.forward(torch.cat([raw_states[v] for v in self.cfg.layers], -1), instruction, raw_mask)


class OffsetLocator(TargetLocator):
    """(vision states [B, N, d], instruction code [B, d]) -> [B, 2] the target's x/y offset from the gripper in
    its heading frame (scaled), pointed at on the `refine_camera`'s tokens (module docstring)."""

    def __init__(self, hidden_size: int, num_layers: int, cfg: LocatorConfig, num_cameras: int = 1,
                 tokens_per_camera: int | None = None):
        if not cfg.refines:
            raise ValueError("OffsetLocator needs policy.locator.refine_camera")
        super().__init__(hidden_size, num_layers, replace(cfg, camera=int(cfg.refine_camera), refine_camera=None,
                                                          token_positions=True), num_cameras, tokens_per_camera)
        self.plate_score = self.height = None  # it answers one thing: where the target is from here

    def forward(self, vision: torch.Tensor, instruction: torch.Tensor, vision_mask: torch.Tensor | None = None) -> torch.Tensor:
        return self._point(vision, instruction, vision_mask)[1]


def heading(eef_axis_angle: torch.Tensor) -> torch.Tensor:
    """[B] the yaw of the gripper frame's x axis in the world x/y plane, from proprio's axis-angle."""
    aa = eef_axis_angle.float()
    angle = aa.norm(dim=-1, keepdim=True)
    k = aa / angle.clamp_min(1e-9)
    c, s = angle.cos(), angle.sin()
    # Rodrigues' first column: R e_x = c e_x + s (k x e_x) + (1 - c) k_x k
    r00 = c[:, 0] + (1 - c[:, 0]) * k[:, 0] ** 2
    r10 = s[:, 0] * k[:, 2] + (1 - c[:, 0]) * k[:, 0] * k[:, 1]
    return torch.atan2(r10, r00)


def rotate_xy(xy: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """[B, 2] x/y rotated by `yaw` [B] (radians) about the vertical."""
    c, s = yaw.cos(), yaw.sin()
    return torch.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], dim=1)


def gripper_offset(target_xy: torch.Tensor, eef_pos: torch.Tensor, eef_axis_angle: torch.Tensor) -> torch.Tensor:
    """[B, 2] metres: the target's x/y relative to the gripper, in its heading frame (OffsetLocator's label)."""
    return rotate_xy(target_xy.float() - eef_pos[:, :2].float(), -heading(eef_axis_angle))


def refine_answer(first: torch.Tensor, current: torch.Tensor, offset: torch.Tensor, eef_pos: torch.Tensor,
                  eef_axis_angle: torch.Tensor, cfg: LocatorConfig) -> torch.Tensor:
    """[B, 5] the answer after one observation: its target x/y = the gripper's + the OffsetLocator's reading
    (`offset`, scaled) where the gripper (raw proprio: position in m, axis-angle) is within `refine_radius`
    of the first answer and at a height in `refine_height` above the table; elsewhere `current` (the
    last such reading, or the first answer)."""
    from anchoralign.sim.tabletop.scene import TABLE_TOP_Z

    pos = eef_pos.float()
    lo, hi = cfg.refine_height
    near = (pos[:, :2] - first[:, :2].float() / GROUNDING_SCALE).norm(dim=1) < cfg.refine_radius
    h = pos[:, 2] - TABLE_TOP_Z
    use = near & (h >= lo) & (h <= hi)
    xy = (pos[:, :2] + rotate_xy(offset.float() / GROUNDING_SCALE, heading(eef_axis_angle))) * GROUNDING_SCALE
    out = current.float().clone()
    out[:, :2] = torch.where(use.unsqueeze(1), xy, out[:, :2])
    return out


def episode_answers(first: torch.Tensor, episode: torch.Tensor, frame: torch.Tensor, offset: torch.Tensor,
                    eef_pos: torch.Tensor, eef_axis_angle: torch.Tensor, cfg: LocatorConfig,
                    hold: int = 0) -> torch.Tensor:
    """[E, T, 5] what a refining policy acts on at every frame of every episode: `refine_answer` applied
    frame by frame from each episode's first answer (`first`, a first_frame_table), as a rollout applies
    it. Inputs per cached frame (any order, duplicates allowed). A frame absent from them keeps the
    answer of the last present frame up to `hold` frames before it, as a rollout that re-reads every
    `hold + 1` steps holds its answer in between; further from one it is NaN."""
    if int(hold) < 0:
        raise ValueError(f"episode_answers: hold must be >= 0 frames, got {hold}")
    ep, fr = episode.long(), frame.long()
    T = int(fr.max()) + 1 if len(fr) else 0
    if len(ep) and int(ep.max()) >= first.shape[0]:  # episodes without a first answer: NaN rows, refused when read
        first = torch.cat([first, torch.full((int(ep.max()) + 1 - first.shape[0], first.shape[1]), float("nan"))])
    E = first.shape[0]
    dense = {k: torch.zeros(E, T, v.shape[1]) for k, v in (("off", offset), ("pos", eef_pos), ("aa", eef_axis_angle))}
    for k, v in (("off", offset), ("pos", eef_pos), ("aa", eef_axis_angle)):
        dense[k][ep, fr] = v.float()
    seen = torch.zeros(E, T, dtype=torch.bool)
    seen[ep, fr] = True
    table = torch.full((E, T, first.shape[1]), float("nan"))
    state = first.float().clone()
    since = torch.full((E,), int(hold) + 1)  # frames since the last present one (none yet: out of reach)
    for t in range(T):
        new = refine_answer(first, state, dense["off"][:, t], dense["pos"][:, t], dense["aa"][:, t], cfg)
        state = torch.where(seen[:, t].unsqueeze(1), new, state)
        since = torch.where(seen[:, t], 0, since + 1)
        table[:, t] = torch.where((since <= int(hold)).unsqueeze(1), state, table[:, t])
    return table


def locator_loss(pred: torch.Tensor, target_m: torch.Tensor) -> torch.Tensor:
    """Smooth L1 (beta 0.1 in scaled units = 1 cm) against targets in world metres."""
    return nn.functional.smooth_l1_loss(pred, target_m.to(pred.dtype) * GROUNDING_SCALE, beta=0.1)


def locator_errors_cm(pred: torch.Tensor, target_m: torch.Tensor) -> dict[str, float]:
    """Mean distance of the target's and the plate's x/y, and mean height error, in centimetres."""
    e = (pred.detach().float() / GROUNDING_SCALE - target_m.float()) * 100
    return {"target_xy_cm": float(e[:, :2].norm(dim=1).mean()), "target_height_cm": float(e[:, 2].abs().mean()),
            "plate_xy_cm": float(e[:, 3:].norm(dim=1).mean())}


def offset_errors_cm(pred: torch.Tensor, target_m: torch.Tensor) -> dict[str, float]:
    """Mean distance (cm) of the OffsetLocator's x/y reading from the target's true offset."""
    return {"offset_xy_cm": float(((pred.detach().float() / GROUNDING_SCALE - target_m.float()) * 100).norm(dim=1).mean())}


def first_frame_table(episode: torch.Tensor, frame: torch.Tensor, answers: torch.Tensor) -> torch.Tensor:
    """[max episode + 1, 5] each episode's answer on its first frame (frame 0); NaN rows for episodes not
    among these frames. What a policy with `read_at: first` acts on for every frame of that episode."""
    first = (frame == 0).nonzero().flatten()
    n = int(episode.max()) + 1 if len(episode) else 0
    table = torch.full((n, answers.shape[1]), float("nan"))
    table[episode[first]] = answers[first].float()
    return table


def per_episode(table: torch.Tensor, episode: torch.Tensor, frame: torch.Tensor | None = None) -> torch.Tensor:
    """[B, 5] the table's rows for these episodes (a first_frame_table), or for these frames of them (an
    episode_answers table, [E, T, 5]); an error names the episodes it lacks."""
    if table.dim() == 3:
        if frame is None:
            raise ValueError("a per-frame answer table (policy.locator.refine_camera) needs the frames' indices")
        ep, fr = episode.long().cpu(), frame.long().cpu()
        E, T = table.shape[:2]
        ok = (ep >= 0) & (ep < E) & (fr >= 0) & (fr < T)
        rows = torch.full((len(ep), table.shape[2]), float("nan"))
        rows[ok] = table[ep[ok], fr[ok]]
        bad = rows.isnan().any(1)
        if bool(bad.any()):
            raise KeyError(f"no locator answer for (episode, frame) {list(zip(ep[bad].tolist(), fr[bad].tolist()))[:8]}: "
                           "the table holds the train/val frames of the run that made it")
        return rows
    ep = episode.long().cpu()
    bad = (ep < 0) | (ep >= table.shape[0])
    rows = table[ep.clamp(0, max(0, table.shape[0] - 1))] if table.shape[0] else torch.full((len(ep), 5), float("nan"))
    bad = bad | rows.isnan().any(1)
    if bool(bad.any()):
        raise KeyError(f"no first-frame locator answer for episodes {sorted(set(ep[bad].tolist()))[:8]}: the table "
                       "holds the train/val episodes of the run that made it (policy.locator.read_at=first)")
    return rows
