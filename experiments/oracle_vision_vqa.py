"""How far can the tiny VLM's language model get when vision is solved? (prints a table)

    python -m experiments.oracle_vision_vqa [--corpus data/vqa] [--steps 3000] [--arms learned,sincos]

The towers are replaced by `LabelVision`: each patch's token is an embedding of its true colour
and kind (the corpus's instance labels through `data/vqa_patches.patch_targets`, on the towers'
8x8 grid) plus a position embedding. The projector and the LM are the tiny VLM's at init and
train with pretraining's loss (all questions of a scene packed in one sequence, per-question
mean), optimiser groups and schedule; held-out VQA accuracy per question type is then what the
LM side reaches in that many steps with perfect per-patch vision. With `tower_shapes` (what the
towers can see) this splits the tiny VLM's VQA gap into its vision and language parts. Arms:

- `learned`: a learned position embedding per patch (init std 0.02, as the towers' own);
- `sincos`: a fixed 2-D sine-cosine embedding of (row, column), plus a learned one per camera:
  explicit coordinates, so spatial questions need no position learning.

The label images: channel 0 holds the colour id, channel 1 the kind id (0-255, constant over a
patch), so `score_examples` and the packed loss run on them unchanged.
"""

from __future__ import annotations

import argparse
import time

import torch
from torch import nn

from anchoralign.benchmarks import parse_arms

ARMS = ("learned", "sincos")
GRID = 8  # the tiny VLM's patch grid (64 px, patch 8)


def sincos_2d(grid: int, dim: int) -> torch.Tensor:
    """[grid * grid, dim] fixed embedding: half the channels encode the row, half the column."""
    if dim % 4:
        raise ValueError(f"sincos position embedding needs dim divisible by 4, got {dim}")
    q = dim // 4
    freq = 1.0 / (100.0 ** (torch.arange(q) / q))
    r, c = torch.meshgrid(torch.arange(grid, dtype=torch.float32), torch.arange(grid, dtype=torch.float32), indexing="ij")
    parts = [f(v.flatten()[:, None] * freq) for v in (r, c) for f in (torch.sin, torch.cos)]
    return torch.cat(parts, 1)


class LabelVision(nn.Module):
    """Stands in for the vision towers: label images [M, 3, H, W] -> patch tokens [M, grid^2, dim]."""

    def __init__(self, dim: int, grid: int, num_colours: int, num_kinds: int, position: str, num_cameras: int = 2):
        super().__init__()
        if position not in ARMS:
            raise ValueError(f"position must be one of {ARMS}, got {position!r}")
        self.grid, self.num_patches, self.num_cameras, self.position = grid, grid * grid, num_cameras, position
        self.colour = nn.Embedding(num_colours, dim)
        self.kind = nn.Embedding(num_kinds, dim)
        if position == "learned":
            self.pos = nn.Parameter(torch.randn(grid * grid, dim) * 0.02)
        else:
            self.register_buffer("pos", sincos_2d(grid, dim))
            self.camera = nn.Parameter(torch.randn(num_cameras, 1, dim) * 0.02)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        p = images.shape[-1] // self.grid
        ids = (images[:, :2, ::p, ::p] * 255).round().long().flatten(2)  # [M, 2, grid^2]
        out = self.colour(ids[:, 0]) + self.kind(ids[:, 1]) + self.pos
        if self.position == "sincos":  # images arrive camera-major per scene (embed_images' flatten)
            out = out + self.camera.repeat(images.shape[0] // self.num_cameras, 1, 1)
        return out


def to_label_images(ds, grid: int = GRID) -> None:
    """Replace a SceneQADataset's images by label images built from its patch targets (in place)."""
    s, n, _, h, _ = ds.images.shape
    p = h // grid

    def up(t: torch.Tensor) -> torch.Tensor:
        return t.view(s, n, grid, grid).repeat_interleave(p, 2).repeat_interleave(p, 3)

    col, kind = up(ds.dense["patch_colour"]), up(ds.dense["patch_kind"])
    ds.images = torch.stack([col, kind, torch.zeros_like(col)], 2).to(torch.uint8)


def run_arm(arm: str, train, held, steps: int, lr: float, scenes_per_batch: int, eval_every: int, eval_items: int,
            final_items: int | None, seed: int = 0) -> dict:
    from anchoralign.data.vqa_patches import PATCH_COLOURS, PATCH_KINDS
    from anchoralign.data.vqa_scoring import score_examples
    from anchoralign.models.backbones.tiny import build_tiny_vlm
    from anchoralign.training.pretrain_vlm import VLMPretrainModule

    bb = build_tiny_vlm(seed=seed)
    bb.vision_backbone = LabelVision(bb.projector.fc1.in_features, GRID, len(PATCH_COLOURS), len(PATCH_KINDS), arm,
                                     bb.num_cameras)
    module = VLMPretrainModule(bb, lr=lr, warmup_steps=60, max_steps=steps, loss_weighting="question", vision_lr_scale=1.0)
    opt_cfg = module.configure_optimizers()
    opt, sched = opt_cfg["optimizer"], opt_cfg["lr_scheduler"]["scheduler"]
    g = torch.Generator().manual_seed(seed)
    probe = held.examples(eval_items)
    curve, t_train = [], 0.0
    for step in range(steps + 1):
        if step % eval_every == 0 and step < steps:
            curve.append((step, score_examples(bb, probe, progress=False).accuracy))
            print(f"[{arm}] step {step}: held-out accuracy {curve[-1][1]:.1%} ({len(probe)} questions)", flush=True)
            bb.train()
        if step == steps:
            break
        t0 = time.perf_counter()
        b = train.collate(torch.randint(0, len(train), (scenes_per_batch,), generator=g).tolist())
        loss = bb.packed_answer_loss(b["images"], b["questions"], b["answers"], weighting="question")
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(bb.parameters(), 1.0)
        opt.step()
        sched.step()
        t_train += time.perf_counter() - t0
    final = score_examples(bb, held.examples(final_items), progress=False)
    curve.append((steps, final.accuracy))
    print(f"[{arm}] step {steps}: held-out accuracy {final.accuracy:.1%} ({final.n} questions)", flush=True)
    return {"arm": arm, "curve": curve, "accuracy": final.accuracy, "questions": final.n,
            "per_type": {t: a for t, (a, _) in final.per_type.items()}, "ms_per_step": 1000 * t_train / max(1, steps)}


def main(argv: list[str] | None = None) -> list[dict]:
    from anchoralign.training.pretrain_vlm import load_split

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--corpus", default="data/vqa", help="a VQA corpus with segmentation (format version 2), 64 px")
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--lr", type=float, default=1e-3, help="pretraining's")
    ap.add_argument("--scenes-per-batch", type=int, default=8, help="pretraining's")
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--eval-items", type=int, default=1500, help="held-out questions scored along the curve")
    ap.add_argument("--final-items", type=int, default=None, help="held-out questions scored at the end (default: all)")
    args = ap.parse_args(argv)
    arms = parse_arms(args.arms, ARMS)
    torch.set_num_threads(1)
    train, held = load_split(args.corpus, "train", patch_grid=GRID), load_split(args.corpus, "heldout", patch_grid=GRID)
    to_label_images(train)
    to_label_images(held)
    rows = [run_arm(a, train, held, args.steps, args.lr, args.scenes_per_batch, args.eval_every, args.eval_items,
                    args.final_items) for a in arms]
    steps = [s for s, _ in rows[0]["curve"]]
    types = list(rows[0]["per_type"])
    print(f"\nheld-out VQA with label vision ({rows[0]['questions']} questions at the end, {args.eval_items} along the "
          f"curve), lr {args.lr}, {args.scenes_per_batch} scenes per step")
    print("| arm | ms/step | " + " | ".join(f"step {s}" for s in steps) + " | " + " | ".join(types) + " |")
    print("|---|---:|" + "---:|" * (len(steps) + len(types)))
    for r in rows:
        print(f"| {r['arm']} | {r['ms_per_step']:.0f} | " + " | ".join(f"{a:.1%}" for _, a in r["curve"]) + " | "
              + " | ".join(f"{r['per_type'][t]:.0%}" for t in types) + " |")
    return rows


if __name__ == "__main__":
    main()
