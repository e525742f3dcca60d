"""Can the tiny VLM's vision towers learn what shape and colour an object is? (prints a table)

    python -m anchoralign.benchmarks.tower_shapes [--corpus data/vqa] [--steps 1000] [--arms a,b,...]
    python -m anchoralign.benchmarks.tower_shapes --arms shipped_frozen [--backbone PATH]   # a VLM's towers

The shipped tiny VLM reads colours but barely shapes (held-out VQA "shape" ~25 %, chance 20 %).
This probe takes the language model out: each object's projected patches, weighted by the share
of its pixels in each patch (the corpus's instance labels, `data/vqa_patches.py`), are averaged,
and linear heads name its shape (5 shapes, chance 20 %) and its colour (11, chance 9 %). Towers, projector and head train
together with AdamW on the train split's front and wrist images; accuracy is over the objects of
held-out scenes. What this can reach bounds what the VLM's shape answers can reach. Arms:

- `default`: the tiny VLM's towers at init (64x64, patch 8, width 64, 2 layers);
- `patch4`: patch 4 (256 patches per image instead of 64);
- `patch4_merge2`: patch 4, each 2x2 block merged before the projector (64 LM tokens, as `default`);
- `merge2`: patch 8 with the 2x2 merger (on a 128x128 corpus: 256 patches, 64 LM tokens);
- `wide`: width 128, 4 layers, 4 heads;
- `conv_stem`: the shipped recipe's towers at init (a two-stage conv stem with coordinate channels);
- `shipped_frozen`: the shipped asset's towers and projector (or `--backbone PATH`'s) frozen, only the
  heads train (how much shape and colour its vision side already carries).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from anchoralign.benchmarks import parse_arms

# arm -> (tower config overrides, projector_merge)
ARMS: dict[str, tuple[dict, int]] = {
    "default": ({}, 1),
    "patch4": ({"patch_size": 4}, 1),
    "patch4_merge2": ({"patch_size": 4}, 2),
    "merge2": ({}, 2),
    "wide": ({"hidden_size": 128, "intermediate_size": 256, "num_hidden_layers": 4, "num_attention_heads": 4}, 1),
    "conv_stem": ({}, 1),
    "shipped_frozen": ({}, 1),
}


def conv_stem_for(image_size: int) -> tuple[list[int], int]:
    """(stem widths, patch in image pixels) as pretrain_vlm builds at 128 px: stages down to a 16x16 map
    (widths ending in 64), patchified into an 8x8 token grid per image."""
    stages = max(1, (image_size // 16).bit_length() - 1)
    return [16, 32, 64][-stages:] if stages <= 3 else [16] * (stages - 3) + [16, 32, 64], image_size // 8


# Held-out objects by how many of their pixels the image shows (object_patch_weights keeps any with >= 6):
# where the probe's errors are. Upper bounds of the bins, in pixels of the image.
PIXEL_BINS = (32, 128, 512)
CAMERA_NAMES = ("front", "wrist")


def load_objects(corpus, n_scenes: int | None, grid: int):
    """Images [M, 3, H, W] (front and wrist of each scene), weights [M, 8, P], shape and colour ids [M, 8],
    and each object's visible pixels and camera index [M, 8]."""
    from anchoralign.data.vqa_patches import object_patch_weights

    ims, ws, ys, cs, px, cam_ix = [], [], [], [], [], []
    for sid in corpus.scene_ids[:n_scenes]:
        img, seg, scene = corpus.images(sid), corpus.segmentation(sid), corpus.scene(sid)
        for ci, cam in enumerate(CAMERA_NAMES):
            w, y, c = object_patch_weights(seg[cam], scene, grid)
            ims.append(img[cam])
            ws.append(w)
            ys.append(y)
            cs.append(c)
            px.append([int((seg[cam] == k + 1).sum()) for k in range(len(y))])  # instance k is label k + 1
            cam_ix.append([ci] * len(y))
    x = torch.from_numpy(np.stack(ims)).permute(0, 3, 1, 2).float().div(255.0)
    return (x, torch.from_numpy(np.stack(ws)), torch.from_numpy(np.stack(ys)), torch.from_numpy(np.stack(cs)),
            torch.tensor(px), torch.tensor(cam_ix))


def breakdown(correct: torch.Tensor, pixels: torch.Tensor, camera: torch.Tensor) -> dict[str, tuple[float, int]]:
    """Accuracy and object count per visible-pixel bin and per camera (objects the probe scores only)."""
    masks: dict[str, torch.Tensor] = {}
    for lo, hi in zip((0, *PIXEL_BINS), (*PIXEL_BINS, None)):
        if hi is None:
            masks[f">= {lo} px"] = pixels >= lo
        else:
            masks[f"{lo}-{hi - 1} px"] = (pixels >= lo) & (pixels < hi)
    for ci, name in enumerate(CAMERA_NAMES):
        masks[name] = camera == ci
    return {k: (float(correct[m].float().mean()) if m.any() else float("nan"), int(m.sum())) for k, m in masks.items()}


def build_arm(arm: str, image_size: int, backbone: str | None = None):
    """(backbone, frozen?) of one arm; only its vision side is used."""
    from anchoralign.models.backbones.prismatic import PrismaticBackbone
    from anchoralign.models.backbones.tiny import load_tiny_vlm, tiny_config
    from anchoralign.models.backbones.tokenizer import build_tiny_tokenizer

    if arm == "shipped_frozen":
        return load_tiny_vlm(backbone), True
    tower, merge = ARMS[arm]
    tok = build_tiny_tokenizer()
    stem, patch = conv_stem_for(image_size) if arm == "conv_stem" else (None, 8)
    cfg = tiny_config(len(tok), image_size=image_size, patch_size=patch, projector_merge=merge, conv_stem=stem,
                      coord_channels=bool(stem))
    cfg.dino.update(tower)
    cfg.siglip.update(tower)
    torch.manual_seed(0)
    return PrismaticBackbone(cfg, tok), False


def run_arm(arm: str, corpus_dir: str, steps: int, lr: float, batch: int, eval_every: int,
            train_scenes: int, eval_scenes: int, backbone: str | None = None) -> dict:
    from anchoralign.data.vqa import VQACorpus
    from anchoralign.sim.tabletop.vocabulary import COLOURS, SHAPES

    train, held = VQACorpus(corpus_dir, "train"), VQACorpus(corpus_dir, "heldout")
    image_size = int(train.meta["image_size"])
    bb, frozen = build_arm(arm, image_size, backbone)
    vision, projector = bb.vision_backbone, bb.projector
    tokens = bb.num_vision_tokens // bb.num_cameras
    grid = math.isqrt(tokens)  # objects are pooled over the LM's vision tokens (after any merge)
    x, w, y, c, _, _ = load_objects(train, train_scenes, grid)
    xe, we, ye, ce, pxe, came = load_objects(held, eval_scenes, grid)
    head = nn.Linear(projector.fc3.out_features, len(SHAPES) + len(COLOURS))  # [shape logits | colour logits]
    ns = len(SHAPES)
    params = list(head.parameters()) if frozen else [*vision.parameters(), *projector.parameters(), *head.parameters()]
    vision.requires_grad_(not frozen)
    projector.requires_grad_(not frozen)
    opt = torch.optim.AdamW(params, lr=lr)

    def logits(xb, wb):
        return head(wb @ projector(bb.merge_patches(vision(xb))))

    def accuracy() -> tuple[float, list[float], float, dict]:
        vision.eval()
        with torch.no_grad():
            out = torch.cat([logits(xe[i:i + 64], we[i:i + 64]) for i in range(0, len(xe), 64)])
        vision.train()
        pred, pred_c = out[..., :ns].argmax(-1), out[..., ns:].argmax(-1)
        seen = ye >= 0
        per = [float((pred[ye == k] == k).float().mean()) if (ye == k).any() else float("nan") for k in range(len(SHAPES))]
        by = breakdown((pred == ye)[seen], pxe[seen], came[seen])
        for ci, cam in enumerate(CAMERA_NAMES):  # [true shape, predicted shape] counts per camera
            m = seen & (came == ci)
            by[f"confusion_{cam}"] = torch.bincount(ye[m] * ns + pred[m], minlength=ns * ns).reshape(ns, ns).tolist()
        return (float((pred[seen] == ye[seen]).float().mean()), per, float((pred_c[seen] == ce[seen]).float().mean()), by)

    g = torch.Generator().manual_seed(0)
    curve, t_train = [], 0.0
    for step in range(steps + 1):
        if step % eval_every == 0 or step == steps:
            acc, per, colour_acc, by = accuracy()
            curve.append((step, acc))
            print(f"[{arm}] step {step}: object shape accuracy {acc:.1%}, colour {colour_acc:.1%}", flush=True)
        if step == steps:
            break
        t0 = time.perf_counter()
        b = torch.randint(0, len(x), (batch,), generator=g)
        out = logits(x[b], w[b]).flatten(0, 1)
        loss = (F.cross_entropy(out[:, :ns], y[b].flatten(), ignore_index=-100)
                + F.cross_entropy(out[:, ns:], c[b].flatten(), ignore_index=-100))
        opt.zero_grad()
        loss.backward()
        opt.step()
        t_train += time.perf_counter() - t0
    return {"arm": arm, "patches_per_image": vision.num_patches, "tokens_per_image": tokens, "ms_per_step": 1000 * t_train / max(1, steps),
            "curve": curve, "final": curve[-1][1], "per_shape": dict(zip(SHAPES, per)), "colour": colour_acc,
            "eval_objects": int((ye >= 0).sum()), "shape_by": by}


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--corpus", default="data/vqa", help="a VQA corpus with segmentation (format version 2)")
    ap.add_argument("--arms", default=",".join(ARMS))
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--batch", type=int, default=32, help="images per step")
    ap.add_argument("--eval-every", type=int, default=250)
    ap.add_argument("--train-scenes", type=int, default=2000)
    ap.add_argument("--eval-scenes", type=int, default=300)
    ap.add_argument("--backbone", default=None, help="backbone folder for shipped_frozen (default: the shipped asset)")
    args = ap.parse_args(argv)
    arms = parse_arms(args.arms, ARMS)
    torch.set_num_threads(1)
    rows = [run_arm(a, args.corpus, args.steps, args.lr, args.batch, args.eval_every, args.train_scenes,
                    args.eval_scenes, args.backbone) for a in arms]
    steps = [s for s, _ in rows[0]["curve"]]
    print(f"\nobject shape (and, last column, colour) accuracy on held-out scenes ({rows[0]['eval_objects']} objects, chance 20 %), lr {args.lr}, "
          f"batch {args.batch}")
    print("| arm | patches/image | LM tokens/image | ms/step | " + " | ".join(f"step {s}" for s in steps) + " | " +
          " | ".join(rows[0]["per_shape"]) + " | colour |")
    print("|---|---:|---:|---:|" + "---:|" * (len(steps) + len(rows[0]["per_shape"]) + 1))
    for r in rows:
        print(f"| {r['arm']} | {r['patches_per_image']} | {r['tokens_per_image']} | {r['ms_per_step']:.0f} | "
              + " | ".join(f"{a:.1%}" for _, a in r["curve"]) + " | "
              + " | ".join(f"{v:.0%}" for v in r["per_shape"].values()) + f" | {r['colour']:.1%} |")
    bins = [k for k in rows[0]["shape_by"] if not k.startswith("confusion_")]
    print("\nfinal shape accuracy by the object's visible pixels and by camera (accuracy, objects)")
    print("| arm | " + " | ".join(bins) + " |")
    print("|---|" + "---:|" * len(bins))
    for r in rows:
        print(f"| {r['arm']} | " + " | ".join(f"{r['shape_by'][k][0]:.1%} ({r['shape_by'][k][1]})" for k in bins) + " |")
    from anchoralign.sim.tabletop.vocabulary import SHAPES

    for r in rows:
        for cam in CAMERA_NAMES:
            print(f"\n{r['arm']}, {cam} camera: objects by true shape (rows) and predicted shape (columns)")
            print("| true \\ predicted | " + " | ".join(SHAPES) + " |")
            print("|---|" + "---:|" * len(SHAPES))
            for name, counts in zip(SHAPES, r["shape_by"][f"confusion_{cam}"]):
                print(f"| {name} | " + " | ".join(str(v) for v in counts) + " |")
    return rows


if __name__ == "__main__":
    main()
