"""Where the target locator is right, and what it needs: error by camera, by episode phase, by fit size (prints a table)

    python -m experiments.locator_reads [--scenes 8000] [--heldout 800] [--cache PATH]
        [--variants "all:2700:3000,front:2700:3000,front:7200:6000"] [overrides ...]

The product's target locator (`models/grounding.py`, fitted by `training/head_warmup.fit_locator`
exactly as the head warm-up fits it) is trained on rendered tabletop scenes (`data/grounding.py`,
seed 0, the warm-up's joint noise) read by the frozen shipped VLM, and scored on

- `--heldout` rendered scenes no variant fitted (the last ones rendered);
- the validation episodes' frames of the embedded demos, by how far into its episode a frame is
  (labelled with the episode's initial positions, which stay where the target is until the grasp):
  their first frames (< 5 % of the episode), the first fifth, and 20-40 % of the way in (the
  approach and descent, when the arm comes between the front camera and the target).

A variant is `camera:scenes:steps[:width[:layers]]`: `camera` is `all` (every camera's tokens) or
`front` (policy.locator.camera=0), `scenes` how many of the rendered scenes it fits (in order),
`steps` its fit steps (batch 64), `layers` the decoder layer pointed at, or layers joined by `+`
(`0+1`: both layers' states side by side, policy.locator.token_layer=[0, 1]). Errors are target
x/y distances in cm: mean, median, 90th percentile, and the share over 8 cm (another object
pointed at).

`--cache` keeps the encoded frames (8,000 scenes + the validation frames: ~1.2 GB, ~10 min to make).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from anchoralign.models.grounding import GROUNDING_SCALE, LocatorConfig, TargetLocator
from anchoralign.training.head_warmup import CachedContexts, HeadWarmupConfig, fit_locator, locate

PHASES = (("val first frames", 0.0, 0.05), ("val first fifth", 0.0, 0.2), ("val 20-40 %", 0.2, 0.4))


@dataclass(frozen=True)
class Variant:
    camera: str
    scenes: int
    steps: int
    width: int = 64
    layers: tuple[int, ...] = (0,)

    @classmethod
    def parse(cls, text: str) -> "Variant":
        parts = text.split(":")
        if not 3 <= len(parts) <= 5 or parts[0] not in ("all", "front"):
            raise ValueError(f"a variant is camera:scenes:steps[:width[:layers]] with camera all|front, got {text!r}")
        layers = tuple(int(v) for v in parts[4].split("+")) if len(parts) == 5 else (0,)
        return cls(parts[0], *map(int, parts[1:4]), layers=layers)

    @property
    def layers_text(self) -> str:
        return "+".join(map(str, self.layers))


def encode(args) -> dict:
    """Render and encode the scenes and the validation frames through the frozen shipped VLM."""
    from torch.utils.data import DataLoader

    from anchoralign.data.grounding import render_scenes
    from anchoralign.training.head_warmup import EvalViewCollate, cache_contexts
    from experiments.grounding_probe import demo_features, frozen_run

    _, dm, policy = frozen_run(args.overrides, num_workers=0)
    view = EvalViewCollate(getattr(getattr(dm, "augment", None), "crop_area", None))
    t0 = time.perf_counter()
    val = cache_contexts(policy, DataLoader(dm.val_set, batch_size=32, collate_fn=view), "cache val frames")
    src = dm.source
    lengths = [src.episode_length(e) for e in range(src.num_episodes)]
    feats = demo_features(src.num_episodes, lengths)  # replays the expert without images: the labels
    print(f"val frames + labels: {time.perf_counter() - t0:.0f} s ({len(val)} frames)", flush=True)
    sample = dm.train_set[0]
    t0 = time.perf_counter()
    scenes = render_scenes(args.scenes, dm.norm_stats, int(sample.actions.shape[0]), cameras=tuple(src.camera_names),
                           image_size=int(sample.images.shape[-1]), seed=0,
                           robot_noise=tuple(HeadWarmupConfig().locator_robot_noise))
    c = cache_contexts(policy, DataLoader(scenes, batch_size=32, collate_fn=view), "cache scenes")
    print(f"scenes: {time.perf_counter() - t0:.0f} s ({len(c)})", flush=True)
    first_layers = slice(0, 2)  # the variants read layer 0 or 1
    return {"scenes": {"raw": c.raw[:, first_layers], "code": c.instruction, "y": torch.from_numpy(scenes.grounding)},
            "val": {"raw": val.raw[:, first_layers], "code": val.instruction,
                    "y": torch.from_numpy(np.concatenate([np.repeat(feats[e][None], lengths[e], 0) for e in dm.val_episodes])),
                    "phase": torch.from_numpy(np.concatenate([np.arange(lengths[e]) / lengths[e] for e in dm.val_episodes]))},
            "num_cameras": int(policy.backbone.num_cameras), "hidden": int(policy.hidden_size)}


class _Holder(torch.nn.Module):  # what fit_locator reads: an object with a `.locator`
    def __init__(self, locator: TargetLocator):
        super().__init__()
        self.locator = locator


def frames(raw: torch.Tensor, code: torch.Tensor, layers: tuple[int, ...]) -> CachedContexts:
    n = raw.shape[0]
    r = raw[:, list(layers)]
    return CachedContexts(r, None, r[:, :, :1], torch.zeros(n, 8), torch.zeros(n, 1, 7),
                          torch.ones(n, 1, dtype=torch.bool), instruction=code)


def errors(pred: torch.Tensor, y: torch.Tensor) -> dict[str, float]:
    xy = ((pred / GROUNDING_SCALE - y) * 100)[:, :2].norm(dim=1)
    return {"mean": float(xy.mean()), "median": float(xy.median()), "p90": float(xy.quantile(0.9)),
            "over_8cm": float((xy > 8).float().mean() * 100)}


def run_variant(d: dict, v: Variant, heldout: int, seed: int = 0) -> dict:
    S, V = d["scenes"], d["val"]
    n = S["raw"].shape[0]
    if v.scenes > n - heldout:
        raise ValueError(f"variant {v} fits {v.scenes} scenes but only {n - heldout} are not held out")
    torch.manual_seed(seed)
    # frames() keeps only the variant's layers, so the locator points at that many leading layers
    cfg = LocatorConfig(token_layer=tuple(range(len(v.layers))), width=v.width, camera=0 if v.camera == "front" else None)
    holder = _Holder(TargetLocator(d["hidden"], len(v.layers), cfg, d["num_cameras"]))
    t0 = time.perf_counter()
    fit_locator(holder, frames(S["raw"][:v.scenes], S["code"][:v.scenes], v.layers), S["y"][:v.scenes],
                HeadWarmupConfig(locator_steps=v.steps, seed=seed), progress=False)
    out = {"fit_s": time.perf_counter() - t0}
    ho = slice(n - heldout, n)
    out["held-out scenes"] = errors(locate(holder, frames(S["raw"][ho], S["code"][ho], v.layers)), S["y"][ho])
    pv = locate(holder, frames(V["raw"], V["code"], v.layers))
    for name, lo, hi in PHASES:
        k = (V["phase"] >= lo) & (V["phase"] < hi)
        out[name] = errors(pv[k], V["y"][k])
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=8000)
    ap.add_argument("--heldout", type=int, default=800)
    ap.add_argument("--variants", default="all:2700:3000,front:2700:3000,front:7200:3000,front:7200:6000,front:7200:12000")
    ap.add_argument("--cache", default=None, help="a .pt file: load the encoded frames from it when it exists, "
                                                  "else write it")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides for the run config (e.g. data.root=...)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    variants = [Variant.parse(t) for t in args.variants.split(",")]
    if args.cache and Path(args.cache).is_file():
        d = torch.load(args.cache, weights_only=True)  # tensors and numbers only: nothing in it runs
    else:
        d = encode(args)
        if args.cache:
            torch.save(d, args.cache)
    cols = ["held-out scenes"] + [p[0] for p in PHASES]
    print("| pointed at | scenes fitted | steps | width | layers | fit (s) | " + " | ".join(cols) + " |")
    print("|---|---:|---:|---:|---:|---:|" + "---:|" * len(cols))
    for v in variants:
        r = run_variant(d, v, args.heldout)
        cells = [f"{r[c]['mean']:.2f} / {r[c]['median']:.2f} / {r[c]['p90']:.1f} / {r[c]['over_8cm']:.0f} %" for c in cols]
        print(f"| {v.camera} | {v.scenes} | {v.steps} | {v.width} | {v.layers_text} | {r['fit_s']:.0f} | " + " | ".join(cells) + " |",
              flush=True)
    print("cells: target x/y error in cm, mean / median / 90th percentile / share over 8 cm")


if __name__ == "__main__":
    main()
