"""Head warm-up: train the new action head on cached backbone features before finetuning (LP-FT).

A freshly initialised action head learns from the backbone's states, and at the start of
finetuning those states are the pretrained backbone's: LoRA's B matrices start at zero, the
frozen arm never changes them, full finetuning starts from the pretrained weights. So the head's
whole input, per frame, is a fixed function of (images, instruction) until the backbone moves:
it can be computed once per frame and the head trained on that cache for thousands of steps,
each costing the head alone. On the embedded default on one CPU core a cached head step at
batch 64 took 0.25 s where a LoRA step with the anchor's teacher takes ~1 s at batch 16, and the
head's training L1 fell from 0.24 to 0.07 in 1,000 cached steps where 600 finetuning steps
reached 0.18 (docs/design.md §6.8, experiments/README.md "frozen_head").

The warm-up is linear probing before finetuning (LP-FT, Kumar et al. 2022): finetuning then
starts from a head that already acts, so the backbone's early gradients are not the noise of a
random head, which is what distorts pretrained features; that is also what anchoring guards.

What it caches: the frames of the train split through `policy.encode` (the action queries at
their current values, the backbone in eval mode, no graph), as fp16 per-layer raw and query
states, with `augmented_views` extra passes through the DataModule's train-split augmentation.
It trains the action head and the proprio projector (what reads the cache) with AdamW on
L_action; nothing else moves. A resumed run skips it: its checkpoint already holds the warmed head.

A policy with a target locator (`policy.locator`, models/grounding.py) first gets its locator:
`locator_scenes` tabletop scenes are rendered (data/grounding.py), cached the same way, and the
locator learns the simulator's target and plate positions from them (`locator_steps`; a tenth of the
scenes held out for the logged error in cm). With the wrist refinement (`refine_camera`), its
OffsetLocator then learns the target's offset from the gripper on `hover_scenes` scenes with the
gripper placed above the target (`hover_steps`). Their answers on the demo frames are then cached too
(each frame's, as a rollout reaches it: models.grounding.episode_answers), so the action head warms
up reading them as it will read them in rollouts.

With `store` (a folder), a finished warm-up is kept there under a digest of everything it read, and a
later run that would compute the same one loads it (training/warm_start.py): the arms of a grid seed
share one warm-up.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import random
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from anchoralign.data.schema import collate
from anchoralign.models.heads.base import HeadContext
from anchoralign.models.seeding import own_seed
from anchoralign.training.module import OptimConfig, lr_schedule

log = logging.getLogger(__name__)


@dataclass
class HeadWarmupConfig:
    steps: int = 0  # 0: no warm-up
    batch_size: int = 64
    lr: float = 1.0e-3
    weight_decay: float = 0.01
    min_lr_ratio: float = 0.1  # cosine from lr to lr * min_lr_ratio
    augmented_views: int = 0  # extra cached passes over the train frames through the train augmentation
    # cache every N-th frame of each demo (from its first): neighbouring frames at 20 Hz look alike, and
    # the wrist refinement's answer is then held over the N - 1 frames between, as a rollout that re-reads
    # every N steps (eval.replan_every) holds it; 1: every frame
    frame_stride: int = 1
    cache_batch_size: int = 32
    seed: int = 0
    # the target locator's scenes (only for a policy with policy.locator; data/grounding.py)
    locator_scenes: int = 3000
    locator_steps: int = 6000
    locator_batch_size: int = 64
    locator_lr: float = 1.0e-3
    locator_robot_noise: tuple[float, float] = (0.02, 0.15)
    # fits of the target locator from as many initial draws, the one with the lowest held-out target error
    # kept: some draws point at the wrong object (11.7 cm held out where two others gave 1.23 on the same
    # scenes; experiments/README.md, "locator_seeds")
    locator_restarts: int = 1
    # the wrist refinement's scenes (only for policy.locator.refine_camera): the gripper placed above the
    # target within `hover_radius` (m) at the refinement's heights, its heading turned up to `hover_yaw_range`
    hover_scenes: int = 6000
    hover_steps: int = 6000
    hover_radius: float = 0.06
    hover_yaw_range: float = 1.0
    # cache the demo frames in a second (forked) process while this one renders and fits the locator's scenes
    # (policies with a locator, single-process training, platforms with fork): the two stages read nothing of
    # each other's, so the result is the same either way (ForkedDemoCache)
    parallel_cache: bool = True
    # a folder of finished warm-ups (training/warm_start.py): a run whose warm-up inputs match an entry
    # loads it instead of recomputing it; null: always compute, keep nothing
    store: str | None = None

    def __post_init__(self):
        if int(self.locator_restarts) < 1:
            raise ValueError(f"head_warmup.locator_restarts must be >= 1 (fits of the locator), got {self.locator_restarts}")
        if int(self.steps) < 0 or int(self.batch_size) < 1 or int(self.cache_batch_size) < 1:
            raise ValueError(f"head_warmup: steps must be >= 0 and batch sizes >= 1, got steps={self.steps}, "
                             f"batch_size={self.batch_size}, cache_batch_size={self.cache_batch_size}")
        if int(self.frame_stride) < 1:
            raise ValueError(f"head_warmup.frame_stride must be >= 1 (1: every demo frame), got {self.frame_stride}")
        if not self.lr > 0 or not 0 <= self.min_lr_ratio <= 1 or int(self.augmented_views) < 0:
            raise ValueError(f"head_warmup: lr must be > 0, min_lr_ratio in [0, 1], augmented_views >= 0; got "
                             f"lr={self.lr}, min_lr_ratio={self.min_lr_ratio}, augmented_views={self.augmented_views}")


@dataclass
class CachedContexts:
    """The action head's inputs for N frames, and their targets."""

    raw: torch.Tensor  # [N, L, Nr, d] fp16
    raw_mask: torch.Tensor | None  # [N, Nr] bool, None when every position is real
    queries: torch.Tensor  # [N, L, Q, d] fp16
    proprio: torch.Tensor  # [N, 8] normalised
    actions: torch.Tensor  # [N, K, 7] normalised
    is_pad: torch.Tensor  # [N, K] bool
    grounding: torch.Tensor | None = None  # [N, 5] the policy's locator's answers (set by `locate`)
    instruction: torch.Tensor | None = None  # [N, d] fp16 the locator's instruction code (policies with a locator)
    episode: torch.Tensor | None = None  # [N] long: the frames' episode indices (rendered scenes: -1)
    frame: torch.Tensor | None = None  # [N] long: their index in the episode

    def __len__(self) -> int:
        return int(self.raw.shape[0])

    def save(self, path) -> None:
        """Write the cache's tensors as safetensors (reading them back runs no code)."""
        from safetensors.torch import save_file

        save_file({f.name: getattr(self, f.name).contiguous() for f in fields(self) if getattr(self, f.name) is not None},
                  str(path))

    @classmethod
    def load(cls, path) -> "CachedContexts":
        from safetensors.torch import load_file

        tensors = load_file(str(path))
        return cls(**{f.name: tensors.get(f.name) for f in fields(cls)})

    def locator_inputs(self, idx, layers: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(vision states of decoder `layers`, concatenated per token, as float; instruction codes; mask) of
        frames `idx`: what TargetLocator.forward reads; only those layers leave fp16."""
        raw = self.raw[idx]
        return (torch.cat([raw[:, v].float() for v in layers], -1), self.instruction[idx],
                None if self.raw_mask is None else self.raw_mask[idx])

    def context(self, idx: torch.Tensor, policy) -> HeadContext:
        """The HeadContext `policy.encode` gave these frames, with the policy's current proprio projector."""
        raw, q = self.raw[idx].float(), self.queries[idx].float()
        g = None if self.grounding is None else self.grounding[idx]
        return HeadContext(raw_states=tuple(raw.unbind(1)), raw_mask=None if self.raw_mask is None else self.raw_mask[idx],
                           query_states=tuple(q.unbind(1)), tokens=raw[:, 0, :1],
                           tokens_mask=torch.ones(len(idx), 1, dtype=torch.bool),
                           proprio=policy.proprio_token(self.proprio[idx], g), grounding=g)


@torch.no_grad()
def cache_contexts(policy, loader, desc: str = "cache", progress: bool = True) -> CachedContexts:
    """Run `policy.encode` over `loader` once (eval mode, no graph) and keep what the head reads."""
    from tqdm.auto import tqdm

    was_training = policy.training
    policy.eval()
    parts = []
    try:
        for b in tqdm(loader, desc=desc, unit="batch", disable=not progress, leave=False):
            out, ctx, _ = policy.encode(b.images, b.instructions, b.proprio)
            code = policy.instruction_code(out).half() if getattr(policy, "locator", None) is not None else None
            parts.append(CachedContexts(torch.stack(ctx.raw_states, 1).half(), ctx.raw_mask,
                                        torch.stack(ctx.query_states, 1).half(), b.proprio, b.actions, b.action_is_pad,
                                        instruction=code, episode=b.episode_index, frame=b.frame_index))
    finally:
        policy.train(was_training)
    if not parts:
        raise ValueError(f"{desc}: the loader yielded no frames to cache")
    return concat(parts)


def concat(parts: list[CachedContexts]) -> CachedContexts:
    """One cache from several; raw positions padded to the longest (vision_text: prompts differ in length)."""
    if len(parts) == 1:
        return parts[0]
    n = max(p.raw.shape[2] for p in parts)

    def mask(p):
        m = torch.ones(len(p), p.raw.shape[2], dtype=torch.bool) if p.raw_mask is None else p.raw_mask
        return nn.functional.pad(m, (0, n - m.shape[1]), value=False)

    def cat(name):
        return None if any(getattr(p, name) is None for p in parts) else torch.cat([getattr(p, name) for p in parts])

    m = torch.cat([mask(p) for p in parts])
    return CachedContexts(torch.cat([nn.functional.pad(p.raw, (0, 0, 0, n - p.raw.shape[2])) for p in parts]),
                          None if bool(m.all()) else m, cat("queries"), cat("proprio"), cat("actions"), cat("is_pad"),
                          instruction=cat("instruction"), episode=cat("episode"), frame=cat("frame"))


def head_l1(policy, data: CachedContexts, batch: int = 256) -> float:
    """L_action (masked L1, normalised units) of the policy's head over a cache."""
    head = policy.action_head
    was = head.training
    head.eval()
    tot, n = 0.0, 0
    try:
        with torch.no_grad():
            for s in range(0, len(data), batch):
                idx = torch.arange(s, min(s + batch, len(data)))
                loss = head.loss(data.context(idx, policy), data.actions[idx], data.is_pad[idx]).loss
                tot, n = tot + float(loss) * len(idx), n + len(idx)
    finally:
        head.train(was)
    return tot / max(1, n)


def fit_head(policy, data: CachedContexts, cfg: HeadWarmupConfig, log_fn=None, progress: bool = True) -> list[float]:
    """Train the action head + proprio projector on cached contexts; returns the loss every 100 steps."""
    from tqdm.auto import tqdm

    heads = [policy.action_head, policy.proprio_projector]
    if getattr(policy, "locator", None) is not None:
        heads.append(policy.locator_projector)
    params = [p for m in heads for p in m.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps = int(cfg.steps)
    # finetuning's own schedule (transformers' cosine to min_lr_ratio * lr), over the warm-up's steps
    sched = lr_schedule(opt, OptimConfig(lr=cfg.lr, schedule="cosine", min_lr_ratio=cfg.min_lr_ratio), steps)
    g = torch.Generator().manual_seed(int(cfg.seed))
    policy.action_head.train()
    policy.proprio_projector.train()
    curve, window = [], []
    bar = tqdm(range(steps), desc="head warm-up", unit="step", disable=not progress)
    for step in bar:
        idx = torch.randint(0, len(data), (int(cfg.batch_size),), generator=g)
        loss = policy.action_head.loss(data.context(idx, policy), data.actions[idx], data.is_pad[idx]).loss
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        window.append(float(loss))
        if (step + 1) % 100 == 0 or step + 1 == steps:
            curve.append(sum(window) / len(window))
            window = []
            bar.set_postfix(loss=f"{curve[-1]:.4f}")
            if log_fn is not None:
                log_fn({"warmup/loss_action": curve[-1], "warmup/lr": sched.get_last_lr()[0]}, step + 1)
    return curve


@torch.no_grad()
def locate(policy, data: CachedContexts, batch: int = 256, idx: torch.Tensor | None = None, module=None) -> torch.Tensor:
    """[N, 5] the policy's locator's answers for cached frames (all, or `idx`; scaled units, models/grounding.py);
    `module`: another of its locators (policy.offset_locator: [N, 2])."""
    loc = policy.locator if module is None else module
    idx = torch.arange(len(data)) if idx is None else idx
    was = loc.training
    loc.eval()
    try:
        out = [loc(*data.locator_inputs(idx[s:s + batch], loc.cfg.layers)) for s in range(0, len(idx), batch)]
    finally:
        loc.train(was)
    return torch.cat(out)


def fit_locator(policy, scenes: CachedContexts, targets_m: torch.Tensor, cfg: HeadWarmupConfig, log_fn=None,
                progress: bool = True, offsets: bool = False) -> dict[str, float]:
    """Train `policy.locator` (or, `offsets`, `policy.offset_locator` on gripper-relative targets, for
    `hover_steps`) on cached rendered scenes (targets in world metres); the last tenth is held out.
    Returns the held-out errors in cm (models.grounding.locator_errors_cm / offset_errors_cm) and the final loss.
    The target locator is fitted `locator_restarts` times, the first from its weights as they are, the
    others from new draws (`redraw`) with their own batch order, and the fit with the lowest held-out
    target error is kept (`restart`: which; its held-out figure is then a selected one)."""
    n = len(scenes)
    n_fit = n - max(1, n // 10) if n >= 2 else n
    loc = policy.offset_locator if offsets else policy.locator
    params = list(loc.parameters())  # frozen outside this fit (VLAPolicy._set_trainable)
    for p in params:
        p.requires_grad_(True)
    try:
        best, best_state, fits = None, None, 1 if offsets else int(cfg.locator_restarts)
        for r in range(fits):
            fit_cfg = cfg
            if r:  # a new draw, and its own batch order
                fit_cfg = replace(cfg, seed=1000 * int(cfg.seed) + r)
                redraw(loc, seed=fit_cfg.seed)
            res = _fit_locator(policy, loc, params, scenes, targets_m, n_fit, fit_cfg,
                               log_fn if r == 0 else None, progress, offsets)
            if fits > 1:
                log.info("locator fit %d of %d: held-out target %.2f cm", r + 1, fits, res["target_xy_cm"])
                res["restart"] = float(r)
            if best is None or res["target_xy_cm"] < best["target_xy_cm"]:
                best, best_state = res, {k: v.clone() for k, v in loc.state_dict().items()}
        loc.load_state_dict(best_state)
        return best
    finally:
        for p in params:
            p.requires_grad_(False)


def redraw(module: nn.Module, seed: int) -> None:
    """New initial weights for `module` from `seed`, drawn as its layers draw them (`reset_parameters`);
    its own parameters (the locator's token_xy) start at zero, as when it is built. The global generator
    comes out as it went in."""
    with own_seed(seed):
        for m in module.modules():
            if m is not module and callable(getattr(m, "reset_parameters", None)):
                m.reset_parameters()
    with torch.no_grad():
        for p in module.parameters(recurse=False):
            p.zero_()


def _fit_locator(policy, loc, params, scenes, targets_m, n_fit, cfg, log_fn, progress, offsets) -> dict[str, float]:
    from tqdm.auto import tqdm

    from anchoralign.models.grounding import locator_errors_cm, locator_loss, offset_errors_cm

    n = len(scenes)
    opt = torch.optim.AdamW(params, lr=cfg.locator_lr, weight_decay=cfg.weight_decay)
    steps = int(cfg.hover_steps if offsets else cfg.locator_steps)
    name = "offset_locator" if offsets else "locator"
    sched = lr_schedule(opt, OptimConfig(lr=cfg.locator_lr, schedule="cosine", min_lr_ratio=cfg.min_lr_ratio), steps)
    g = torch.Generator().manual_seed(int(cfg.seed))
    loc.train()
    window, last = [], float("nan")
    bar = tqdm(range(steps), desc=f"{name} warm-up", unit="step", disable=not progress)
    for step in bar:
        idx = torch.randint(0, n_fit, (int(cfg.locator_batch_size),), generator=g)
        pred = loc(*scenes.locator_inputs(idx, loc.cfg.layers))
        loss = locator_loss(pred, targets_m[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        window.append(float(loss.detach()))
        if (step + 1) % 100 == 0 or step + 1 == steps:
            last = sum(window) / len(window)
            window = []
            bar.set_postfix(loss=f"{last:.4f}")
            if log_fn is not None:
                log_fn({f"warmup/loss_{name}": last}, step + 1)
    held = torch.arange(n_fit, n)
    errors = (offset_errors_cm if offsets else locator_errors_cm)(locate(policy, scenes, idx=held, module=loc),
                                                                  targets_m[held])
    return {**errors, "loss": last}


def answer_frames(policy, pl_module, train: CachedContexts, val: CachedContexts | None, source=None,
                  hold: int = 0) -> None:
    """The locator's answers the head will read on the cached demo frames, as it reads them in
    rollouts: every frame's own (`read_at: every`), its episode's first frame's (`read_at: first`), or
    that refined by the wrist camera as the episode reached the frame (`refine_camera`; `source`, the
    DataModule's EpisodeSource, gives the frames' raw proprio; `hold`: each refined answer also stands for
    the uncached frames after it, models.grounding.episode_answers). The table of the last two also feeds
    finetuning, through `pl_module.set_episode_grounding`."""
    from anchoralign.models.grounding import per_episode

    parts = [train] + ([] if val is None else [val])
    if not policy.reads_locator_once:
        for p in parts:
            p.grounding = locate(policy, p)
        return
    table = episode_table(policy, parts, source, hold)
    for p in parts:
        p.grounding = per_episode(table, p.episode, p.frame)
    if hasattr(pl_module, "set_episode_grounding"):
        pl_module.set_episode_grounding(table)


def episode_table(policy, parts: list[CachedContexts], source=None, hold: int = 0) -> torch.Tensor:
    """The answers a `read_at: first` policy acts on for these caches' episodes: the first-frame table
    (models.grounding.first_frame_table, [E, 5]: the locator reads only frames 0), or with the wrist
    refinement the per-frame one (models.grounding.episode_answers, [E, T, 5]: every cached frame's
    OffsetLocator reading, in order, and its raw proprio from `source`)."""
    from anchoralign.models.grounding import episode_answers, first_frame_table

    episode, frame, answers = [], [], []
    for p in parts:
        first = (p.frame == 0).nonzero().flatten()
        episode.append(p.episode[first])
        frame.append(p.frame[first])
        answers.append(locate(policy, p, idx=first))
    table = first_frame_table(torch.cat(episode), torch.cat(frame), torch.cat(answers))
    if not getattr(policy, "refines_locator", False):
        return table
    if source is None:
        raise ValueError("policy.locator.refine_camera: the per-frame answers need the data's EpisodeSource (raw proprio)")
    ep, fr = torch.cat([p.episode for p in parts]), torch.cat([p.frame for p in parts])
    raw = raw_proprio(source, ep, fr)
    offsets = torch.cat([locate(policy, p, module=policy.offset_locator) for p in parts])
    return episode_answers(table, ep, fr, offsets, raw[:, :3], raw[:, 3:6], policy.locator.cfg, hold=hold)


def raw_proprio(source, episode: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
    """[N, 8] the frames' proprio as recorded (the normalised copy in a cache is clipped to q01/q99)."""
    states = {int(e): torch.as_tensor(source.states(int(e)), dtype=torch.float32) for e in episode.unique().tolist()}
    return torch.stack([states[int(e)][int(f)] for e, f in zip(episode.tolist(), frame.tolist())]) if len(episode) \
        else torch.zeros(0, 8)


def first_frame_grounding(policy, datasets, crop_area: float | None = None, batch_size: int = 32, source=None) -> torch.Tensor:
    """`episode_table` of these ChunkDatasets' episodes, their first frames (with the wrist refinement:
    all their frames) cached as the rollout sees them; for runs that have no head warm-up."""
    from torch.utils.data import Subset

    refines = getattr(policy, "refines_locator", False)
    parts = [cache_contexts(policy, DataLoader(ds if refines else Subset(ds, ds.first_frames().tolist()),
                                               batch_size=batch_size, collate_fn=EvalViewCollate(crop_area)),
                            "locate first frames", progress=False)
             for ds in datasets]
    return episode_table(policy, parts, source)


class EvalViewCollate:
    """`collate`, then the rollout's view of the frames: the centre crop of the training crop's area
    (models/rollout.py applies it to every observation when the run trained with random crops)."""

    def __init__(self, crop_area: float | None):
        self.crop_area = crop_area

    def __call__(self, samples):
        from anchoralign.data.transforms import center_crop_resize

        batch = collate(samples)
        if self.crop_area and float(self.crop_area) < 1:
            batch.images = center_crop_resize(batch.images, float(self.crop_area))
        return batch


def cache_datamodule(policy, datamodule, cfg: HeadWarmupConfig, progress: bool = True) -> tuple[CachedContexts, CachedContexts | None]:
    """The train split as the rollout sees it (plus `augmented_views` passes through the train
    augmentation) and the val split, also as the rollout sees it; every `frame_stride`-th frame of each."""
    from torch.utils.data import Subset

    from anchoralign.data.datamodule import AugmentCollate

    aug = getattr(datamodule, "augment", None)
    eval_view = EvalViewCollate(getattr(aug, "crop_area", None))
    bs = int(cfg.cache_batch_size)
    # the DataModule's loader workers decode the next frames while this process encodes
    workers = int(getattr(datamodule, "num_workers", 0) or 0)

    def loader(ds, collate_fn):
        if int(cfg.frame_stride) > 1:
            ds = Subset(ds, ds.strided_frames(int(cfg.frame_stride)).tolist())
        return DataLoader(ds, batch_size=bs, collate_fn=collate_fn, num_workers=workers)

    parts = [cache_contexts(policy, loader(datamodule.train_set, eval_view), "cache train frames", progress)]
    if cfg.augmented_views and aug is None:
        raise ValueError("head_warmup.augmented_views > 0 but the data has no augmentation (data.augment=null)")
    for v in range(int(cfg.augmented_views)):
        torch.manual_seed(int(cfg.seed) + 1 + v)
        parts.append(cache_contexts(policy, loader(datamodule.train_set, AugmentCollate(aug)),
                                    f"cache augmented view {v + 1}", progress))
    val_set = getattr(datamodule, "val_set", None)
    val = None
    if val_set is not None and len(val_set):
        val = cache_contexts(policy, loader(val_set, eval_view), "cache val frames", progress)
    return concat(parts), val


class ForkedDemoCache:
    """`cache_datamodule` in a second process while this one goes on with the locator's scenes and fits.

    Why: the demo-frame cache (~10 min for 300 demos here) and the locator's stages (~12 min) read nothing
    of each other's (the cache runs the backbone, the locator stages render scenes and fit the locator,
    which `policy.encode` does not read), and a warm-up in one process leaves the second core idle. Why a
    fork: the child starts from this process's memory as it is (the policy, the DataModule and its open
    dataset), so nothing is pickled or rebuilt, and it draws from the same random state the cache would have
    started from here (`HeadWarmup._warm_up` gives each stage its own copy of the generators, so their order
    does not matter). The child only encodes; it never renders (a forked OSMesa context is not safe). It
    hands the cache back as safetensors files in a temporary folder (TMPDIR), removed on `close`.
    """

    def __init__(self, policy, datamodule, cfg: HeadWarmupConfig):
        self.dir = Path(tempfile.mkdtemp(prefix="anchoralign-demo-cache-"))
        self.proc = mp.get_context("fork").Process(target=_cache_in_child, args=(policy, datamodule, cfg, self.dir),
                                                   name="anchoralign demo-frame cache")
        self.proc.start()
        log.info("head warm-up: caching the demo frames in a second process (pid %d) while the locator's scenes "
                 "are rendered and fitted here", self.proc.pid)

    @staticmethod
    def available(trainer) -> bool:
        """Whether a fork can cache beside this process: one process trains, and the platform forks."""
        return int(getattr(trainer, "world_size", 1) or 1) == 1 and "fork" in mp.get_all_start_methods()

    def result(self) -> tuple[CachedContexts, CachedContexts | None, float]:
        """Wait for the child: (train cache, val cache or None, the child's seconds)."""
        t0 = time.perf_counter()
        self.proc.join()
        if self.proc.exitcode != 0:
            err = self.dir / "error.txt"
            why = err.read_text() if err.exists() else f"it exited with code {self.proc.exitcode}"
            raise RuntimeError(f"head_warmup: the second process caching the demo frames failed:\n{why}\n"
                               f"callbacks.head_warmup.parallel_cache=false caches them in this process instead")
        val = self.dir / "val.safetensors"
        out = (CachedContexts.load(self.dir / "train.safetensors"), CachedContexts.load(val) if val.exists() else None,
               float((self.dir / "seconds").read_text()))
        log.info("head warm-up: the demo-frame cache (%d frames, %.0f s in the second process) was waited for %.0f s",
                 len(out[0]), out[2], time.perf_counter() - t0)
        return out

    def close(self) -> None:
        if self.proc.is_alive():  # this process failed or was interrupted first
            self.proc.terminate()
            self.proc.join(30)
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> "ForkedDemoCache":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _cache_in_child(policy, datamodule, cfg: HeadWarmupConfig, out: Path) -> None:
    """ForkedDemoCache's child: cache, write, and say how long it took (or what went wrong)."""
    import traceback

    t0 = time.perf_counter()
    try:
        train, val = cache_datamodule(policy, datamodule, cfg, progress=False)
        train.save(out / "train.safetensors")
        if val is not None:
            val.save(out / "val.safetensors")
        (out / "seconds").write_text(f"{time.perf_counter() - t0:.1f}")
    except BaseException:
        (out / "error.txt").write_text(traceback.format_exc())
        raise


def cache_scenes(policy, datamodule, cfg: HeadWarmupConfig, progress: bool = True,
                 hover: bool = False) -> tuple[CachedContexts, torch.Tensor, torch.Tensor]:
    """Render `locator_scenes` tabletop scenes (`hover`: `hover_scenes` with the gripper above the target,
    data.grounding.render_hover_scenes) as the rollout sees them and cache them; (cache, their
    GROUNDING_FEATURES in metres, their raw proprio)."""
    from anchoralign.data.grounding import render_hover_scenes, render_scenes

    sample = datamodule.train_set[0]
    aug = getattr(datamodule, "augment", None)
    common = dict(norm_stats=datamodule.norm_stats, chunk_size=int(sample.actions.shape[0]),
                  cameras=tuple(datamodule.source.camera_names), image_size=int(sample.images.shape[-1]),
                  seed=int(cfg.seed), progress=progress)
    if hover:
        scenes = render_hover_scenes(int(cfg.hover_scenes), radius=float(cfg.hover_radius),
                                     heights=policy.locator.cfg.refine_height, yaw_range=float(cfg.hover_yaw_range), **common)
    else:
        scenes = render_scenes(int(cfg.locator_scenes), robot_noise=tuple(cfg.locator_robot_noise), **common)
    loader = DataLoader(scenes, batch_size=int(cfg.cache_batch_size), collate_fn=EvalViewCollate(getattr(aug, "crop_area", None)))
    return (cache_contexts(policy, loader, f"cache {'hover' if hover else 'locator'} scenes", progress),
            torch.from_numpy(scenes.grounding), torch.from_numpy(scenes.proprio))


# HeadWarmupConfig fields that say how the warm-up runs, not what it computes: not part of its store key
HOW_NOT_WHAT = ("store", "parallel_cache")

# The stages a computed warm-up records (HeadWarmup.result), in the order they run, with their names.
WARMUP_STAGES = (("locator scenes", "locator_cache_s"), ("locator fit", "locator_train_s"),
                 ("hover scenes", "hover_cache_s"), ("hover fit", "hover_train_s"),
                 ("demo-frame cache", "cache_s"), ("head steps", "train_s"))


def warmup_stage_seconds(record: dict[str, Any]) -> list[tuple[str, float]]:
    """(stage, seconds) of a warm-up this run computed; [] for one it loaded (its stage times are the maker's).
    A demo-frame cache made in a second process (ForkedDemoCache) is named so: its seconds overlapped the
    locator stages', and the warm-up's wall time is `wall_s`, not the sum."""
    if "store_load_s" in record:
        return []
    beside = bool(record.get("cache_beside_locator"))
    return [(f"{name} (second process, beside the locator stages)" if beside and k == "cache_s" else name, float(record[k]))
            for name, k in WARMUP_STAGES if k in record]


def warmup_seconds(record: dict[str, Any]) -> float:
    """Seconds this run's train stage spent on its head warm-up (a metrics.json `head_warmup` record): the
    store's key, load and any wait for another copy's entry when it was loaded, its wall time when computed
    (the stages' sum for records written before the wall time was). A loaded record still carries its maker's
    stage times, which are not this run's."""
    if "store_load_s" in record:
        return float(record["store_load_s"])
    if "wall_s" in record:
        return float(record["wall_s"])
    return sum(v for _, v in warmup_stage_seconds(record))


class HeadWarmup(pl.Callback):
    """Runs the warm-up at the start of `fit` (not when resuming); logs `warmup/*`."""

    def __init__(self, **kw):
        self.cfg = HeadWarmupConfig(**kw)
        self.result: dict[str, float] = {}

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not self.cfg.steps or trainer.ckpt_path or trainer.global_step > 0:
            return
        if not hasattr(pl_module, "policy"):  # VLM pretraining shares the callbacks group: no action head there
            log.info("head_warmup: %s has no policy, nothing to warm up", type(pl_module).__name__)
            return
        dm = trainer.datamodule
        if dm is None or getattr(dm, "train_set", None) is None:
            raise ValueError("head_warmup needs the run's DataModule (set up before fit)")
        policy = pl_module.policy
        logger = trainer.logger

        def log_fn(metrics, step):
            if logger is not None:
                logger.log_metrics(metrics, step=step)

        store, key = None, None
        if self.cfg.store:
            from anchoralign.training.warm_start import WarmStartStore, warm_start_key

            store = WarmStartStore(self.cfg.store)
            t0 = time.perf_counter()
            # where the warm-up is kept and whether its cache ran in a second process change nothing it computes
            key = warm_start_key(policy, dm, {k: v for k, v in asdict(self.cfg).items() if k not in HOW_NOT_WHAT},
                                 getattr(pl_module, "run_config", None))
            hit = store.load(key["key"], policy)
            if hit is None and trainer.is_global_zero:  # another process may be computing this very warm-up
                hit = store.hold_or_wait(key["key"], policy)
            if hit is not None:
                if hit.episode_grounding is not None and hasattr(pl_module, "set_episode_grounding"):
                    pl_module.set_episode_grounding(hit.episode_grounding)
                self.result = {**hit.result, "store_entry": str(hit.path), "store_load_s": round(time.perf_counter() - t0, 1)}
                log_fn({"warmup/val_loss_action": self.result.get("val_loss_action_after", float("nan"))},
                       int(self.cfg.steps))
                log.info("head warm-up: loaded from the warm-start store, %s (key and load %.1f s; when it was made: "
                         "val L_action %.4f, held-out target %.2f cm). head_warmup.store=null recomputes it",
                         hit.path, self.result["store_load_s"], self.result.get("val_loss_action_after", float("nan")),
                         self.result.get("locator_heldout_target_xy_cm", float("nan")))
                pl_module.train()
                return
        # The global generators come out as they went in, so finetuning draws the same batches, dropout and
        # augmentation whether the warm-up ran or came from the store (and with or without a warm-up).
        py_state, np_state = random.getstate(), np.random.get_state()
        try:
            with torch.random.fork_rng():
                self._warm_up(trainer, pl_module, dm, policy, log_fn)
            random.setstate(py_state)
            np.random.set_state(np_state)
            if store is not None and trainer.is_global_zero:
                path = store.save(key, policy, self.result, getattr(pl_module, "episode_grounding", None))
                self.result["store_entry"] = str(path)
                log.info("head warm-up: kept in the warm-start store, %s", path)
        finally:
            if store is not None and trainer.is_global_zero:
                store.release(key["key"])
        pl_module.train()

    def _warm_up(self, trainer, pl_module, dm, policy, log_fn) -> None:
        # The demo-frame cache and the locator's stages each draw from their own copy of the random
        # generators (fork_rng), so the head's steps start from the same state whether the two ran one
        # after the other or side by side (ForkedDemoCache), and in either order.
        t_start = time.perf_counter()
        has_locator = getattr(policy, "locator", None) is not None
        progress = trainer.is_global_zero
        beside = has_locator and self.cfg.parallel_cache and self.cfg.locator_scenes and ForkedDemoCache.available(trainer)
        with ForkedDemoCache(policy, dm, self.cfg) if beside else contextlib.nullcontext() as job:
            if job is None:  # the cache here, first
                t0 = time.perf_counter()
                with torch.random.fork_rng():
                    train, val = cache_datamodule(policy, dm, self.cfg, progress=progress)
                t_cache = time.perf_counter() - t0
            if has_locator:
                with torch.random.fork_rng():
                    self.result.update(self._warm_locator(policy, dm, log_fn, progress))
            if job is not None:
                train, val, t_cache = job.result()
                self.result["cache_beside_locator"] = True
        if has_locator:
            answer_frames(policy, pl_module, train, val, dm.source, hold=int(self.cfg.frame_stride) - 1)
        t1 = time.perf_counter()
        before_val = head_l1(policy, val) if val is not None else float("nan")
        curve = fit_head(policy, train, self.cfg, log_fn, progress=trainer.is_global_zero)
        self.result.update({"frames": len(train), "cache_s": round(t_cache, 1),
                            "train_s": round(time.perf_counter() - t1, 1),
                            "wall_s": round(time.perf_counter() - t_start, 1),
                            "loss_action_final": curve[-1] if curve else float("nan"),
                            "val_loss_action_before": before_val,
                            "val_loss_action_after": head_l1(policy, val) if val is not None else float("nan")})
        log_fn({"warmup/val_loss_action": self.result["val_loss_action_after"]}, int(self.cfg.steps))
        log.info("head warm-up: %d cached frames in %.0f s, %d steps in %.0f s; train L_action %.4f, val %.4f -> %.4f",
                 len(train), t_cache, self.cfg.steps, self.result["train_s"], self.result["loss_action_final"],
                 before_val, self.result["val_loss_action_after"])

    def metrics(self) -> dict:
        """For metrics.json (train_policy collects callbacks' `metrics()`): where the warm-up's time went, its
        held-out errors, and the store entry it came from or went to."""
        return {"head_warmup": dict(self.result)} if self.result else {}

    def _warm_locator(self, policy, dm, log_fn, progress: bool) -> dict[str, float]:
        """Render, cache and fit the locator's scenes (module docstring); its held-out errors, logged."""
        if not self.cfg.locator_scenes:
            log.info("head_warmup: locator_scenes=0, the policy's locator keeps its initial weights")
            return {}
        world = getattr(dm, "benchmark", None)
        if world not in ("tabletop", "tabletop_pro", "tabletop_plus", "tabletop_semantic"):
            raise ValueError(f"policy.locator learns from rendered tabletop scenes, but this data comes from "
                             f"{world!r} (data.benchmark): set policy.locator=null for data of another world")
        t0 = time.perf_counter()
        scenes, targets, _ = cache_scenes(policy, dm, self.cfg, progress)
        t_cache = time.perf_counter() - t0
        res = fit_locator(policy, scenes, targets, self.cfg, log_fn, progress)
        out = {"locator_scenes": len(scenes), "locator_cache_s": round(t_cache, 1),
               "locator_train_s": round(time.perf_counter() - t0 - t_cache, 1),
               **{f"locator_heldout_{k}": v for k, v in res.items()}}
        log_fn({f"warmup/locator_heldout_{k}": v for k, v in res.items() if k != "loss"}, int(self.cfg.locator_steps))
        log.info("locator warm-up: %d scenes rendered + cached in %.0f s, %d x %d steps in %.0f s; held-out target "
                 "%.2f cm, plate %.2f cm (fit %d kept)", len(scenes), t_cache, self.cfg.locator_restarts,
                 self.cfg.locator_steps, out["locator_train_s"], res["target_xy_cm"], res["plate_xy_cm"],
                 int(res.get("restart", 0)) + 1)
        if getattr(policy, "refines_locator", False) and self.cfg.hover_scenes:
            out.update(self._warm_offset_locator(policy, dm, log_fn, progress))
        return out

    def _warm_offset_locator(self, policy, dm, log_fn, progress: bool) -> dict[str, float]:
        """Render, cache and fit the wrist refinement's hover scenes; its held-out errors, logged."""
        from anchoralign.models.grounding import gripper_offset

        t0 = time.perf_counter()
        scenes, targets, raw = cache_scenes(policy, dm, self.cfg, progress, hover=True)
        t_cache = time.perf_counter() - t0
        res = fit_locator(policy, scenes, gripper_offset(targets[:, :2], raw[:, :3], raw[:, 3:6]), self.cfg, log_fn,
                          progress, offsets=True)
        out = {"hover_scenes": len(scenes), "hover_cache_s": round(t_cache, 1),
               "hover_train_s": round(time.perf_counter() - t0 - t_cache, 1),
               **{f"offset_locator_heldout_{k}": v for k, v in res.items()}}
        log_fn({f"warmup/offset_locator_heldout_{k}": v for k, v in res.items() if k != "loss"}, int(self.cfg.hover_steps))
        log.info("offset locator warm-up: %d hover scenes rendered + cached in %.0f s, %d steps in %.0f s; held-out "
                 "offset %.2f cm", len(scenes), t_cache, self.cfg.hover_steps, out["hover_train_s"], res["offset_xy_cm"])
        return out
