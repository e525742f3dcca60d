"""How far does behaviour cloning from the images get without a VLM? (prints a table)

    python -m experiments.visual_bc [--data data/tabletop[,PATH...]] [--steps 5000] [--episodes 50]
        [--pool flatten|spatial_softmax] [--image-size 64] [--crop-area 0.9] [--replan-every 4] [--eval-seed 2]

A small CNN reads both cameras (the training datamodule's batches, with VLA-Adapter's
augmentation), FiLM-conditioned on the instruction's target colour and shape words (one-hot; no
language model), plus the proprio, and predicts the K-action chunk with the VLA's masked L1 in the
normalised action space. It runs on the standard `tabletop` suite through `VLARolloutPolicy`, the
VLA's own rollout path (centre crop, de-normalisation, gripper threshold, open-loop chunks).

It sits between `privileged_bc` (perception solved: true positions in, no images) and the VLA: the
gap to `privileged_bc` is what perceiving the target in these 64 px images costs with this many
demos, and a VLA below this baseline reads its images worse than a from-scratch CNN does.
Each `--data` folder (a LeRobot dataset, e.g. `python collect.py n_episodes=300 out=PATH`) is one row.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from anchoralign.data.schema import ACTION_DIM, CAMERAS, PROPRIO_DIM
from anchoralign.models.heads.base import masked_mean
from anchoralign.sim.tabletop.vocabulary import COLOURS, SHAPES


def target_words(instruction: str) -> tuple[int, int]:
    """(colour id, shape id) of the instruction's target: its first colour and first shape word."""
    words = instruction.split()
    colour = next((i for i, c in enumerate(COLOURS) if c in words), None)
    shape = next((i for i, s in enumerate(SHAPES) if s in words), None)
    if colour is None or shape is None:
        raise ValueError(f"instruction {instruction!r} names no target colour and shape of the tabletop world")
    return colour, shape


class FiLMCNNPolicy(nn.Module):
    """Per camera a 4-block stride-2 CNN with GroupNorm (64 px -> 4x4x128), each block FiLM-modulated
    by the target's colour and shape embeddings (zero-initialised: training starts unconditioned);
    the cameras' maps and the proprio go through an MLP to the [K, 7] chunk. `pool`: "flatten" (the
    maps as they are) or "spatial_softmax" (robomimic's / Diffusion Policy's keypoints: `keypoints`
    1x1-conv channels per camera, each a softmax over the map, read out as its expected x and y;
    with 3 blocks, 64 px -> 8x8 maps, so the keypoints have a finer grid to point on).

    `backbone.num_cameras`, `action_head.action_dim`, `chunk_size` and `predict_actions` are the
    parts of the VLA policy interface that `VLARolloutPolicy` uses."""

    def __init__(self, chunk_size: int = 8, image_size: int = 64, num_cameras: int = len(CAMERAS),
                 channels: tuple[int, ...] = (32, 64, 128, 128), width: int = 512, pool: str = "flatten",
                 keypoints: int = 32):
        super().__init__()
        if pool not in ("flatten", "spatial_softmax"):
            raise ValueError(f"pool must be 'flatten' or 'spatial_softmax', got {pool!r}")
        self.pool = pool
        if image_size % 2 ** len(channels):
            raise ValueError(f"image_size {image_size} must be divisible by {2 ** len(channels)}")
        self.chunk_size = int(chunk_size)
        self.backbone = SimpleNamespace(num_cameras=num_cameras)
        self.action_head = SimpleNamespace(action_dim=ACTION_DIM)
        ins = (3, *channels[:-1])
        self.convs = nn.ModuleList(nn.Conv2d(i, o, 3, stride=2, padding=1) for i, o in zip(ins, channels))
        self.norms = nn.ModuleList(nn.GroupNorm(8, c) for c in channels)
        self.splits = [c for c in channels for _ in range(2)]  # (scale, shift) per block
        self.colour = nn.Embedding(len(COLOURS), sum(self.splits))
        self.shape = nn.Embedding(len(SHAPES), sum(self.splits))
        nn.init.zeros_(self.colour.weight)
        nn.init.zeros_(self.shape.weight)
        side = image_size // 2 ** len(channels)
        self.camera = nn.Parameter(torch.zeros(num_cameras, channels[-1], 1, 1))
        if pool == "spatial_softmax":
            self.keypoints = nn.Conv2d(channels[-1], keypoints, 1)
            features = num_cameras * keypoints * 2
        else:
            features = num_cameras * channels[-1] * side * side
        self.mlp = nn.Sequential(nn.Linear(features + PROPRIO_DIM, width), nn.GELU(),
                                 nn.Linear(width, width), nn.GELU(), nn.Linear(width, self.chunk_size * ACTION_DIM))

    def forward(self, images: torch.Tensor, instructions: list[str], proprio: torch.Tensor) -> torch.Tensor:
        b, n = images.shape[:2]
        ids = torch.tensor([target_words(i) for i in instructions], device=images.device)
        film = (self.colour(ids[:, 0]) + self.shape(ids[:, 1])).repeat_interleave(n, 0).split(self.splits, 1)
        x = images.flatten(0, 1)
        for k, (conv, norm) in enumerate(zip(self.convs, self.norms)):
            scale, shift = film[2 * k][:, :, None, None], film[2 * k + 1][:, :, None, None]
            x = F.gelu(norm(conv(x)) * (1 + scale) + shift)
        x = x.view(b, n, *x.shape[1:]) + self.camera
        if self.pool == "spatial_softmax":
            x = spatial_softmax(self.keypoints(x.flatten(0, 1))).view(b, -1)
        return self.mlp(torch.cat([x.flatten(1), proprio], 1)).view(b, self.chunk_size, ACTION_DIM)

    def predict_actions(self, images, instructions, proprio) -> torch.Tensor:
        return self(images, instructions, proprio)


def spatial_softmax(maps: torch.Tensor) -> torch.Tensor:
    """[N, C, H, W] -> [N, C, 2]: each channel's softmax over the map, as its expected (x, y) in [-1, 1]."""
    n, c, h, w = maps.shape
    p = maps.flatten(2).softmax(-1).view(n, c, h, w)
    ys = torch.linspace(-1, 1, h, device=maps.device)
    xs = torch.linspace(-1, 1, w, device=maps.device)
    return torch.stack([(p.sum(2) * xs).sum(-1), (p.sum(3) * ys).sum(-1)], -1)


def masked_l1(pred: torch.Tensor, batch) -> torch.Tensor:
    """The Bridge Attention head's L1: mean over the real (not padded) steps of the chunk."""
    return masked_mean((pred - batch.actions).abs(), batch.action_is_pad)


def make_datamodule(root: str | Path, batch_size: int, num_workers: int, seed: int, image_size: int | None = None,
                    crop_area: float = 1.0):
    """The training datamodule as `conf/data/tabletop.yaml` builds it (augmentation, split, stats), its
    frames resized to `image_size` and randomly cropped to `crop_area` (the rollout then centre-crops)."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    from anchoralign.paths import conf_dir

    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        cfg = compose(config_name="train", overrides=[f"data.root={Path(root).resolve()}", f"data.batch_size={batch_size}",
                                                      f"data.num_workers={num_workers}", f"seed={seed}", "data.collect=null",
                                                      f"data.image_size={'null' if image_size is None else int(image_size)}",
                                                      f"data.augment.crop_area={float(crop_area)}"])
    dm = instantiate(cfg.data)
    dm.setup("fit")
    return dm


def fit(dm, steps: int, lr: float = 3e-4, seed: int = 0, log_every: int = 500,
        pool: str = "flatten") -> tuple[FiLMCNNPolicy, float, float]:
    """Train on the datamodule's train split; returns (model, last train-batch L1, val L1)."""
    torch.manual_seed(seed)
    sample = dm.train_set[0]
    # spatial softmax points on the maps of 3 blocks (64 px -> 8x8), flatten reads 4 blocks' 4x4
    channels = (32, 64, 128) if pool == "spatial_softmax" else (32, 64, 128, 128)
    model = FiLMCNNPolicy(dm.chunk_size, image_size=sample.images.shape[-1], num_cameras=sample.images.shape[0],
                          channels=channels, pool=pool)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=max(2, steps), pct_start=0.05)

    def val_l1() -> float:
        model.eval()
        with torch.no_grad():
            out = [float(masked_l1(model(b.images, b.instructions, b.proprio), b)) for b in dm.val_dataloader()]
        model.train()
        return float(np.mean(out)) if out else float("nan")

    step, loss, t0 = 0, torch.zeros(()), time.perf_counter()
    while step < steps:
        for b in dm.train_dataloader():
            loss = masked_l1(model(b.images, b.instructions, b.proprio), b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            if step % log_every == 0 and step < steps:
                print(f"step {step} ({time.perf_counter() - t0:.0f} s): train L1 {loss.item():.4f}, val L1 {val_l1():.4f}",
                      flush=True)
            if step >= steps:
                break
    return model.eval(), loss.item(), val_l1()


def main(argv: list[str] | None = None) -> list[dict]:
    from anchoralign.evaluation.runner import evaluate
    from anchoralign.models.rollout import VLARolloutPolicy
    from anchoralign.training.train_policy import run_meta

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="data/tabletop", help="comma-separated LeRobot dataset folders (one row each)")
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=3e-4)
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes on the tabletop suite")
    ap.add_argument("--workers", type=int, default=2, help="evaluation workers")
    ap.add_argument("--loader-workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pool", default="flatten", choices=("flatten", "spatial_softmax"))
    ap.add_argument("--image-size", type=int, default=None, help="resize the frames (default: as collected)")
    ap.add_argument("--crop-area", type=float, default=1.0, help="random-crop area in training (< 1: random shifts)")
    ap.add_argument("--replan-every", type=int, default=None, help="default: each chunk open-loop")
    ap.add_argument("--eval-seed", type=int, default=None, help="the benchmark's scene seed (default: its own)")
    args = ap.parse_args(argv)
    roots = [Path(p) for p in args.data.split(",")]
    missing = [str(p) for p in roots if not (p / "meta" / "info.json").is_file()]
    if missing:
        raise SystemExit(f"no LeRobot dataset at {missing}; collect one with `python collect.py n_episodes=N out=PATH`")
    torch.set_num_threads(1)
    rows = []
    for root in roots:
        t0 = time.perf_counter()
        dm = make_datamodule(root, args.batch_size, args.loader_workers, args.seed, args.image_size, args.crop_area)
        model, train_l1, val_l1 = fit(dm, args.steps, lr=args.lr, seed=args.seed, pool=args.pool)
        train_s = time.perf_counter() - t0
        meta = run_meta(dm, dm.train_set[0].images)  # what train.py records: cameras, image size, eval crop
        policy = VLARolloutPolicy(model, dm.norm_stats, meta=meta, name="visual_bc")
        res = evaluate(policy, "tabletop", episodes=args.episodes, workers=args.workers, progress=True,
                       checkpoint_name=f"visual_bc_{root.name}", measure_alignment=False,
                       replan_every=args.replan_every, seed=args.eval_seed)
        rows.append({"data": str(root), "episodes": len(dm.train_episodes) + len(dm.val_episodes),
                     "train_episodes": len(dm.train_episodes), "train_l1": train_l1, "val_l1": val_l1,
                     "success": float(res.summary["pooled"]), "eval_episodes": args.episodes,
                     "train_s": train_s, "wall_s": time.perf_counter() - t0})
    loop = "open-loop chunks" if args.replan_every is None else f"replanning every {args.replan_every} steps"
    print(f"\nvisual BC (FiLM CNN, {args.pool}, no VLM) on tabletop ({args.episodes} episodes, {loop}, benchmark seed "
          f"{'default' if args.eval_seed is None else args.eval_seed}, {args.steps} steps, batch {args.batch_size}, "
          f"{args.image_size or 'collected'} px, crop area {args.crop_area})")
    print("| data | demos (train) | train L1 | val L1 | success | train s |\n|---|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['data']} | {r['episodes']} ({r['train_episodes']}) | {r['train_l1']:.4f} | {r['val_l1']:.4f} | "
              f"{r['success']:.0%} | {r['train_s']:.0f} |")
    return rows


if __name__ == "__main__":
    main()
