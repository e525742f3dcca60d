"""Can a from-scratch tiny VLM learn to *look*? A minimal probe of its vision pathway (prints a table).

    python -m experiments.vision_needle [--steps 400] [--spot 4] [--arms a,b,...]

Task: a grey 64x64 front image with one coloured square (`--spot` pixels, centred in a random
8x8 patch; the wrist image is blank); 8 colours, so chance is 12.5%. A linear head on the last
prompt position's final hidden state trains with cross-entropy together with the randomly
initialised tiny VLM (`build_tiny_vlm`). Arms:

- `solid`: the whole front image is the colour (no search: the mean over patches carries it);
- `patch_probe`: the head reads the spot's own projected patch (no LM: is the colour in the patch?);
- `synthetic_patches`: the LM gets ideal patches (one random vector per colour among identical
  background vectors) in place of the towers' output;
- `frozen_vision`: real towers and projector, both frozen at init (only the LM and head learn);
- `frozen_towers`: the towers frozen at init, the projector trains at the full lr;
- `trainable_towers`: everything trains at the full lr (the old pretraining recipe);
- `scaled_vision`: everything trains, towers + projector at lr x `--vision-lr-scale` (pretraining's).

Accuracy on fresh batches after `steps`. This isolates the failure behind the first tiny VLM's low
VQA score: the LM needs a few hundred steps before it attends to the right patch, and a projector
training at the full lr meanwhile washes the image signal out (its output norm grows ~40x), after
which the LM stays near chance. See the README's tiny-VLM section for the measured table.
"""

from __future__ import annotations

import argparse
import time

import torch
import torch.nn.functional as F

from anchoralign.benchmarks import parse_arms

COLOURS = torch.tensor([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [0, 0, 0], [1, 0, 1], [0, 1, 1], [.5, .25, 0]],
                       dtype=torch.float32)
ARMS = ("solid", "patch_probe", "synthetic_patches", "frozen_vision", "frozen_towers", "trainable_towers",
        "scaled_vision")


def make_batch(n: int, spot: int, solid: bool, g: torch.Generator, size: int = 64, patch: int = 8):
    """Images [n, 2, 3, size, size], colour labels [n], and the index of the spot's patch."""
    y = torch.randint(len(COLOURS), (n,), generator=g)
    img = torch.full((n, 2, 3, size, size), 0.8)
    cells = size // patch
    where = torch.randint(cells * cells, (n,), generator=g)
    o = (patch - spot) // 2
    for i in range(n):
        rgb = COLOURS[y[i]].view(3, 1, 1)
        if solid:
            img[i, 0] = rgb
        else:
            r, c = divmod(int(where[i]), cells)
            img[i, 0, :, r * patch + o : r * patch + o + spot, c * patch + o : c * patch + o + spot] = rgb
    return img, y, where


def run_arm(arm: str, steps: int, spot: int, lr: float, batch: int, seed: int, vision_lr_scale: float = 0.1) -> dict:
    from anchoralign.models.backbones.tiny import build_tiny_vlm
    from anchoralign.training.pretrain_vlm import VISION_SIDE

    m = build_tiny_vlm(seed=seed)
    if spot > m.config.dino["patch_size"]:
        raise ValueError(f"--spot {spot} is larger than a patch ({m.config.dino['patch_size']} px)")
    d = m.hidden_size
    head = torch.nn.Linear(d, len(COLOURS))
    if arm in ("frozen_towers", "frozen_vision"):
        m.vision_backbone.requires_grad_(False)
    if arm == "frozen_vision":
        m.projector.requires_grad_(False)
    vision = {id(p) for n, p in m.named_parameters() if n.startswith(VISION_SIDE)}  # pretraining's grouping
    scale = vision_lr_scale if arm == "scaled_vision" else 1.0
    groups = [[p for p in [*m.parameters(), *head.parameters()] if p.requires_grad and (id(p) in vision) == v]
              for v in (False, True)]
    opt = torch.optim.AdamW([{"params": groups[0], "lr": lr}, {"params": groups[1], "lr": lr * scale}], lr=lr)
    g = torch.Generator().manual_seed(seed)
    ideal = torch.randn(len(COLOURS) + 1, d, generator=g) * 0.05  # synthetic_patches: colours..., background
    prompt = m._encode([m.prompt.action_prompt("pick up the mug")])[0]

    def features(img, y, where):
        if arm == "patch_probe":
            return m.embed_images(img)[torch.arange(len(y)), where]
        if arm == "synthetic_patches":
            patches = ideal[-1].expand(len(y), m.num_vision_tokens, d).clone()
            patches[torch.arange(len(y)), where] = ideal[y]
        else:
            patches = m.embed_images(img)
        a = m._assemble(patches, [prompt] * len(y), None)
        return m._decode(a.inputs_embeds, a.attention_mask, a.position_ids)[1][:, -1]

    t0 = time.perf_counter()
    for _ in range(steps):
        img, y, where = make_batch(batch, spot, arm == "solid", g)
        loss = F.cross_entropy(head(features(img, y, where)), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        img, y, where = make_batch(256, spot, arm == "solid", g)
        acc = float((head(features(img, y, where)).argmax(-1) == y).float().mean())
    return {"arm": arm, "accuracy": acc, "final_loss": float(loss.detach()), "s": time.perf_counter() - t0}


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--spot", type=int, default=4, help="side of the coloured square in pixels (patches are 8)")
    ap.add_argument("--lr", type=float, default=1e-3, help="pretraining's lr (at 3e-3 scaled_vision stayed at chance)")
    ap.add_argument("--vision-lr-scale", type=float, default=0.1, help="scaled_vision: towers + projector lr factor")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--arms", default=",".join(ARMS))
    a = ap.parse_args(argv)
    arms = parse_arms(a.arms, ARMS)
    torch.set_num_threads(1)
    rows = [run_arm(arm, a.steps, a.spot, a.lr, a.batch, a.seed, a.vision_lr_scale) for arm in arms]
    print(f"### Vision needle: {a.spot}px spot, {a.steps} steps, batch {a.batch}, lr {a.lr} (chance 12.5%)\n")
    print("| arm | accuracy | final loss | seconds |\n|---|---:|---:|---:|")
    for r in rows:
        print(f"| {r['arm']} | {r['accuracy']:.1%} | {r['final_loss']:.3f} | {r['s']:.0f} |")
    return rows


if __name__ == "__main__":
    main()
