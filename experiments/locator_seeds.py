"""How much the target locator's held-out error depends on the warm-up's seed, and on which part of it (prints a table)

    python -m experiments.locator_seeds [--scene-seeds 0,1] [--fit-seeds 0,1] [overrides ...]

The default run's locator (policy.locator, fitted in the head warm-up: training/head_warmup.py) got
1.23 cm held out at `seed=0` and 3.11 cm at `seed=1` on the same VLM and demos, and that run's policy
succeeded 53 against 70/100. The warm-up's seed decides two things: which scenes are rendered (and so
which tenth is held out) and the locator's initial weights and batch order. This crosses them, with
the product's own functions (`cache_scenes`, `fit_locator`) and the default config:

- scene seed: `cache_scenes` renders `locator_scenes` scenes with `HeadWarmupConfig.seed` = it;
- fit seed: the locator's initial weights (`torch.manual_seed`, as `models/policy.build_policy` draws them
  from `warmup_seed`) and `fit_locator`'s batch generator.

A cell is the held-out target x/y error in cm (mean / median / 90th percentile / share over 8 cm: another
object pointed at) on that scene seed's own held-out tenth, as the warm-up logs it, and, to tell a harder
held-out tenth from a worse fit, on the other scene seed's held-out tenth as well.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch
from omegaconf import OmegaConf

from anchoralign.models.grounding import GROUNDING_SCALE
from anchoralign.models.policy import build_policy
from anchoralign.training.head_warmup import HeadWarmupConfig, cache_scenes, fit_locator, locate

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--scene-seeds", default="0,1")
ap.add_argument("--fit-seeds", default="0,1")
ap.add_argument("overrides", nargs="*", help="Hydra overrides for the run config")


def errors(pred: torch.Tensor, y: torch.Tensor) -> str:
    xy = ((pred / GROUNDING_SCALE - y) * 100)[:, :2].norm(dim=1)
    return (f"{float(xy.mean()):.2f} / {float(xy.median()):.2f} / {float(xy.quantile(0.9)):.1f} / "
            f"{float((xy > 8).float().mean() * 100):.0f} %")


def main(argv=None) -> None:
    from experiments.grounding_probe import frozen_run

    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    # the frozen arm: the same states the LoRA arms' warm-up reads (LoRA's B is zero), the same new modules
    cfg, dm, policy = frozen_run(args.overrides, num_workers=0)
    base = HeadWarmupConfig(**{k: v for k, v in dict(cfg.callbacks.head_warmup).items()
                               if k in {f.name for f in dataclasses.fields(HeadWarmupConfig)}})
    scene_seeds = [int(s) for s in args.scene_seeds.split(",")]
    fit_seeds = [int(s) for s in args.fit_seeds.split(",")]
    data = {}
    for s in scene_seeds:
        t0 = time.perf_counter()
        scenes, y, _ = cache_scenes(policy, dm, dataclasses.replace(base, seed=s), progress=False)
        n = len(scenes)
        ho = torch.arange(n - max(1, n // 10), n)  # fit_locator holds out the last tenth
        data[s] = (scenes, y, ho)
        print(f"scene seed {s}: {n} scenes rendered + cached in {time.perf_counter() - t0:.0f} s", flush=True)
    print("| scene seed | fit seed | fit (s) | own held-out tenth | " +
          " | ".join(f"scene seed {o}'s held-out" for o in scene_seeds) + " |")
    print("|---:|---:|---:|---|" + "---|" * len(scene_seeds))
    for s in scene_seeds:
        scenes, y, _ = data[s]
        for f in fit_seeds:  # the locator's initial weights exactly as a run with warmup_seed=f draws them
            policy.locator.load_state_dict(build_policy(OmegaConf.merge(cfg, {"warmup_seed": f})).locator.state_dict())
            t0 = time.perf_counter()
            res = fit_locator(policy, scenes, y, dataclasses.replace(base, seed=f), progress=False)
            fit_s = time.perf_counter() - t0
            cells = [errors(locate(policy, data[o][0], idx=data[o][2]), data[o][1][data[o][2]]) for o in scene_seeds]
            print(f"| {s} | {f} | {fit_s:.0f} | {res['target_xy_cm']:.2f} | " + " | ".join(cells) + " |", flush=True)
    print("cells: target x/y error in cm on a scene seed's held-out tenth, mean / median / 90th percentile / share over 8 cm; "
          "'own held-out tenth' is fit_locator's own figure (the warm-up's log line)")


if __name__ == "__main__":
    main()
