"""How well the wrist camera tells where the target is from the gripper: the OffsetLocator's variants (prints a table)

    python -m experiments.offset_reads [--scenes 4000] [--heldout 500] [--steps 4000] [--cache PATH] [overrides ...]

The wrist refinement (`policy.locator.refine_camera`, models/grounding.py, docs/design.md §6.9) reads
the target's x/y offset from the gripper in the wrist camera's tokens. This renders hover scenes as
the head warm-up does (`data.grounding.render_hover_scenes`: the gripper placed by inverse kinematics
above the target, within `--radius`, at the refinement's default heights, its heading turned up to
1 rad), encodes them through the frozen shipped VLM, and fits the OffsetLocator (`fit_locator(...,
offsets=True)`, as the warm-up fits it) on all but the last `--heldout` scenes, in four variants:

- the label in the gripper's heading frame (the product's: `models.grounding.gripper_offset`) or in
  the world's x/y;
- with or without a learned x/y per token slot added to what each token predicts
  (`token_positions`; the product's OffsetLocator always has it).

Cells: held-out error in cm, mean / median / 90th percentile; the slope of the prediction on the
true offset (1 = unbiased, 0.5 = it says half the distance); and the mean error by the true
offset's length.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from anchoralign.models.grounding import LocatorConfig, OffsetLocator, gripper_offset
from anchoralign.training.head_warmup import CachedContexts, HeadWarmupConfig, fit_locator, locate

BINS = ((0.0, 1.5), (1.5, 3.0), (3.0, 4.5), (4.5, 9.0))


def encode(args) -> dict:
    from torch.utils.data import DataLoader

    from anchoralign.data.grounding import render_hover_scenes
    from anchoralign.training.head_warmup import EvalViewCollate, cache_contexts
    from experiments.grounding_probe import frozen_run

    _, dm, policy = frozen_run(args.overrides, num_workers=0)
    sample = dm.train_set[0]
    t0 = time.perf_counter()
    scenes = render_hover_scenes(args.scenes, dm.norm_stats, int(sample.actions.shape[0]),
                                 cameras=tuple(dm.source.camera_names), image_size=int(sample.images.shape[-1]),
                                 seed=1, radius=args.radius, heights=LocatorConfig().refine_height)
    view = EvalViewCollate(getattr(getattr(dm, "augment", None), "crop_area", None))
    c = cache_contexts(policy, DataLoader(scenes, batch_size=32, collate_fn=view), "cache hover scenes")
    print(f"hover scenes: {time.perf_counter() - t0:.0f} s ({len(c)})", flush=True)
    raw = torch.from_numpy(scenes.proprio)
    target = torch.from_numpy(scenes.grounding[:, :2])
    return {"raw": c.raw[:, :1], "code": c.instruction, "gripper": gripper_offset(target, raw[:, :3], raw[:, 3:6]),
            "world": target - raw[:, :2], "num_cameras": int(policy.backbone.num_cameras),
            "hidden": int(policy.hidden_size), "tokens": int(policy.backbone.num_vision_tokens)}


class _Holder(torch.nn.Module):  # what fit_locator(offsets=True) reads: an object with an `.offset_locator`
    def __init__(self, loc: OffsetLocator):
        super().__init__()
        self.offset_locator = loc


def run_variant(d: dict, frame: str, table: bool, heldout: int, steps: int, seed: int = 0) -> dict:
    n = d["raw"].shape[0]
    cams = d["num_cameras"]
    torch.manual_seed(seed)
    loc = OffsetLocator(d["hidden"], 1, LocatorConfig(refine_camera=1), cams, d["tokens"] // cams)
    if not table:
        loc.token_xy = None
    cache = CachedContexts(d["raw"], None, d["raw"][:, :, :1], torch.zeros(n, 8), torch.zeros(n, 1, 7),
                           torch.ones(n, 1, dtype=torch.bool), instruction=d["code"])
    y = d[frame].float()
    fit = torch.arange(n - heldout)
    held = torch.arange(n - heldout, n)
    sub = CachedContexts(cache.raw[fit], None, cache.queries[fit], cache.proprio[fit], cache.actions[fit],
                         cache.is_pad[fit], instruction=cache.instruction[fit])
    t0 = time.perf_counter()
    # fit_locator holds out its own last tenth of what it is given; the table's cells are the scenes held out here
    fit_locator(_Holder(loc), sub, y[fit], HeadWarmupConfig(hover_steps=steps, seed=seed), progress=False, offsets=True)
    pred = locate(None, cache, idx=held, module=loc) / 10.0
    e = (pred - y[held]).norm(dim=1) * 100
    r = y[held].norm(dim=1) * 100
    out = {"fit_s": time.perf_counter() - t0, "mean": float(e.mean()), "median": float(e.median()),
           "p90": float(e.quantile(0.9)), "slope": float((pred * y[held]).sum() / (y[held] ** 2).sum())}
    for lo, hi in BINS:
        k = (r >= lo) & (r < hi)
        out[f"{lo:g}-{hi:g} cm"] = float(e[k].mean()) if bool(k.any()) else float("nan")
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=4000)
    ap.add_argument("--heldout", type=int, default=500)
    ap.add_argument("--steps", type=int, default=4000)
    ap.add_argument("--radius", type=float, default=0.05, help="hover offsets drawn within this disc (m)")
    ap.add_argument("--cache", default=None, help="a .pt file: load the encoded scenes from it when it exists, else write it")
    ap.add_argument("overrides", nargs="*", help="train.py overrides for the frozen run (data.root=...)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.cache and Path(args.cache).exists():
        d = torch.load(args.cache, weights_only=False)
    else:
        d = encode(args)
        if args.cache:
            torch.save(d, args.cache)
    if not 0 < args.heldout < d["raw"].shape[0]:
        raise SystemExit(f"--heldout must be in (0, {d['raw'].shape[0]})")
    head = ["label frame", "token positions", "fit (s)", "held out: mean / median / p90 (cm)", "slope"] + \
        [f"|offset| {lo:g}-{hi:g} cm" for lo, hi in BINS]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for frame in ("gripper", "world"):
        for table in (True, False):
            r = run_variant(d, frame, table, args.heldout, args.steps)
            cells = [frame, "yes" if table else "no", f"{r['fit_s']:.0f}",
                     f"{r['mean']:.2f} / {r['median']:.2f} / {r['p90']:.2f}", f"{r['slope']:.2f}"] + \
                [f"{r[f'{lo:g}-{hi:g} cm']:.2f}" for lo, hi in BINS]
            print("| " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
