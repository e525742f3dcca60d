"""Where does a tiny VLM lose an object's position on the way to its answer? (prints a table)

    python -m experiments.spatial_reads [--backbone PATH] [--corpus data/vqa] [--scenes 1000]

On the held-out scenes of a VQA corpus (format >= 3: instance labels and the gripper's position):

1. **Tokens.** Each object's LM-input patches, pooled per camera (`object_patch_weights`), against
   its (x, y) on the table: ridge R^2, two-fold over scenes. Does the image side hand the LM where
   things are?
2. **Answer state.** The LM's final state at the position that predicts the first answer word of
   "where is the {a} ?" (`packed_answer_loss(return_states=True)`), against the named object's
   (x, y): ridge R^2, two-fold. Does the LM fetch it?
3. **Answers.** Greedy answers, exact match, split the way the first two reads suggest: "where" by
   its first word (the row: depth, x) and second word (the column: lateral, y) and by the number of
   objects in the scene; "gripper", "direction" and "task_direction" by the answer word (an x word:
   forward / backward, a y word: left / right, or up / down); "relation" by axis.

x is depth (the row word, forward / backward, in front of / behind), y is lateral (the column word,
left / right). The coordinates are `data/vqa_patches`' normalised ones ([-1, 1] over the VQA region).
"""

from __future__ import annotations

import argparse
import math
import time
from collections import defaultdict

import numpy as np
import torch

from anchoralign.data.vqa_patches import question_referents

LATERAL_WORDS = ("left", "right")
DEPTH_WORDS = ("forward", "backward")


def ridge_r2(x: np.ndarray, y: np.ndarray, groups: np.ndarray, lam: float = 1e-1) -> np.ndarray:
    """Two-fold (by group parity) ridge R^2 per column of y; x [n, d], y [n, k]."""
    pred = np.zeros_like(y)
    for fold in (0, 1):
        tr, te = groups % 2 != fold, groups % 2 == fold
        x1 = np.concatenate([x[tr], np.ones((int(tr.sum()), 1))], 1)
        w = np.linalg.solve(x1.T @ x1 + lam * np.eye(x1.shape[1]), x1.T @ y[tr])
        pred[te] = np.concatenate([x[te], np.ones((int(te.sum()), 1))], 1) @ w
    return 1 - ((pred - y) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)


def answer_axis(qtype: str, question: str, answer: str) -> str | None:
    if qtype == "relation":
        return "y" if (" left of " in question or " right of " in question) else "x"
    if answer in LATERAL_WORDS:
        return "y"
    if answer in DEPTH_WORDS:
        return "x"
    if answer in ("up", "down"):
        return "z"
    return None


@torch.no_grad()
def read(backbone, ds, corpus, scenes: int, progress: bool = True) -> dict:
    grid = math.isqrt(backbone.num_vision_tokens // backbone.num_cameras)
    tok_x, tok_y, tok_cam, tok_g = [], [], [], []
    st_x, st_y, st_g = [], [], []
    hits: dict[tuple, list[bool]] = defaultdict(list)
    n = min(scenes, len(ds))
    t0 = time.perf_counter()
    for i in range(n):
        sid = ds.scene_ids[i]
        scene = corpus.scene(sid)
        images = ds.images[i : i + 1].float().div(255.0)
        patches = backbone.embed_images(images)[0].reshape(backbone.num_cameras, grid * grid, -1)
        weights = ds.dense["object_weights"][i]  # [cameras, max objects, grid^2]
        for cam in range(backbone.num_cameras):
            pooled = (weights[cam] @ patches[cam]).numpy()
            for k, obj in enumerate(scene["objects"]):
                if weights[cam, k].sum() > 0:
                    xyz, _ = question_referents(f"where is the {obj['colour']} {obj['shape']} ?", "where",
                                                {**scene, "objects": [obj]})
                    tok_x.append(pooled[k]), tok_y.append(xyz[0, :2]), tok_cam.append(cam), tok_g.append(i)
        qas = [(q, a, t) for q, a, t in ds.qas[i] if t in ("where", "gripper", "direction", "task_direction", "relation")]
        if not qas:
            continue
        where = [(q, a) for q, a, t in qas if t == "where"]
        if where:
            _, states, question = backbone.packed_answer_loss(images, [[q for q, _ in where]], [[a for _, a in where]],
                                                              return_states=True)
            first = torch.tensor([int((question == k).nonzero()[0]) for k in range(len(where))])
            for (q, _), h in zip(where, states[first].numpy()):
                xyz, mask = question_referents(q, "where", scene)
                if mask[0]:
                    st_x.append(h), st_y.append(xyz[0, :2]), st_g.append(i)
        preds = backbone.generate(images.expand(len(qas), *images.shape[1:]), [q for q, _, _ in qas], max_new_tokens=4)
        n_obj = len(scene["objects"])
        for (q, a, t), p in zip(qas, preds):
            p = p.strip()
            if t == "where":
                hits[("where", "both words")].append(p == a)
                hits[("where", "row word (x)")].append(p.split()[:1] == a.split()[:1])
                hits[("where", "column word (y)")].append(p.split()[1:2] == a.split()[1:2])
                hits[("where", f"{n_obj} objects")].append(p == a)
            else:
                axis = answer_axis(t, q, a)
                if axis is not None:
                    hits[(t, f"{axis} answers")].append(p == a)
        if progress and (i + 1) % 100 == 0:
            print(f"  {i + 1}/{n} scenes, {time.perf_counter() - t0:.0f} s", flush=True)
    tok_x, tok_y, tok_cam, tok_g = map(np.asarray, (tok_x, tok_y, tok_cam, tok_g))
    out = {"tokens": {}, "answer_state": {}, "answers": {k: (float(np.mean(v)), len(v)) for k, v in sorted(hits.items())}}
    for cam in range(backbone.num_cameras):
        sel = tok_cam == cam
        out["tokens"][cam] = (ridge_r2(tok_x[sel], tok_y[sel], tok_g[sel]), int(sel.sum()))
    out["answer_state"] = (ridge_r2(np.asarray(st_x), np.asarray(st_y), np.asarray(st_g)), len(st_x))
    return out


def items_of_first_scenes(corpus, scenes: int) -> int:
    """How many items the corpus's first `scenes` scenes hold (a scene's questions are contiguous)."""
    seen: set[int] = set()
    for k, item in enumerate(corpus):
        seen.add(int(item.scene_id))
        if len(seen) > scenes:
            return k
    return k + 1


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbone", default=None, help="a backbone folder (default: the shipped tiny VLM)")
    ap.add_argument("--corpus", default="data/vqa")
    ap.add_argument("--split", default="heldout")
    ap.add_argument("--scenes", type=int, default=1000)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from anchoralign.data.vqa import open_corpus
    from anchoralign.models.backbones.prismatic import PrismaticBackbone
    from anchoralign.models.backbones.tiny import tiny_vlm_asset_dir
    from anchoralign.training.pretrain_vlm import SceneQADataset

    backbone = PrismaticBackbone.from_pretrained(args.backbone or tiny_vlm_asset_dir()).eval()
    grid = math.isqrt(backbone.num_vision_tokens // backbone.num_cameras)
    corpus = open_corpus(args.corpus, args.split)
    ds = SceneQADataset(corpus, limit_items=items_of_first_scenes(corpus, args.scenes), patch_grid=grid)
    r = read(backbone, ds, corpus, args.scenes)
    print(f"\n{args.backbone or 'shipped tiny VLM'} on {args.corpus} ({args.split}, {len(ds)} scenes)\n")
    print("| read | x (depth) R^2 | y (lateral) R^2 | n |\n|---|---:|---:|---:|")
    for cam, (r2, n) in r["tokens"].items():
        print(f"| pooled object tokens, camera {cam} | {r2[0]:.3f} | {r2[1]:.3f} | {n} |")
    r2, n = r["answer_state"]
    print(f"| answer state of 'where is the ...' | {r2[0]:.3f} | {r2[1]:.3f} | {n} |")
    print("\n| question | split | accuracy | n |\n|---|---|---:|---:|")
    for (t, split), (acc, n) in r["answers"].items():
        print(f"| {t} | {split} | {100 * acc:.1f} % | {n} |")


if __name__ == "__main__":
    main()
