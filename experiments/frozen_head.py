"""Does the frozen tiny VLM hand the action head what it needs? (prints a table)

    python -m experiments.frozen_head [--steps 5000] [--batch 64] [--episodes 20] [overrides ...]

The frozen arm's backbone output is a fixed function of (images, instruction): its queries learn
nothing through a frozen backbone (models/policy.py). So its head context can be computed once per
frame and the head trained on the cache for as many steps as a CPU allows; a training step then
costs the head alone (~4 ms a sample here, against ~65 ms for a LoRA step with the anchor's teacher).
Frames are cached without image augmentation, through the product's head warm-up
(`anchoralign.training.head_warmup`, `callbacks.head_warmup.steps` in a training run). The trained
head and proprio projector are exported with the policy and rolled out on `tabletop` through the
evaluation runner.

Per action dimension it reports L1 in raw action units against the L1 of predicting the
per-dimension median (a policy that sees nothing), on the training and validation episodes.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from anchoralign.training.head_warmup import CachedContexts, HeadWarmupConfig, cache_datamodule, fit_head


def per_dim_l1(policy, data: CachedContexts, norm_stats) -> tuple[np.ndarray, np.ndarray]:
    """(model, median-predictor) L1 per action dimension in raw units over the non-padded steps."""
    preds = []
    with torch.no_grad():
        for s in range(0, len(data), 256):
            idx = torch.arange(s, min(s + 256, len(data)))
            preds.append(policy.action_head.predict(data.context(idx, policy)))
    pred = torch.cat(preds).numpy()
    keep = ~data.is_pad.numpy()
    p_raw = norm_stats.unnormalize_action(pred)[keep]
    t_raw = norm_stats.unnormalize_action(data.actions.numpy())[keep]
    return np.abs(p_raw - t_raw).mean(0), np.abs(t_raw - np.median(t_raw, 0)).mean(0)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--episodes", type=int, default=20, help="tabletop rollouts (0: none)")
    ap.add_argument("--replan-every", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="outputs/experiments/frozen_head")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides of conf/train.yaml (frozen_backbone is applied)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)

    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from anchoralign.models.artefact import save_policy
    from anchoralign.models.policy import build_policy
    from anchoralign.paths import conf_dir
    from anchoralign.training.train_policy import run_meta

    with initialize_config_dir(str(conf_dir()), version_base=None):
        cfg = compose("train", return_hydra_config=True,
                      overrides=["+experiment=frozen_backbone", "data.augment=null", "data.num_workers=1",
                                 "data.batch_size=32", *args.overrides])
    HydraConfig.instance().set_config(cfg)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("fit")
    policy = build_policy(cfg).eval()
    policy.set_proprio_bounds(dm.norm_stats.proprio_q01, dm.norm_stats.proprio_q99)  # policy.locator.relative
    wcfg = HeadWarmupConfig(steps=args.steps, batch_size=args.batch, lr=args.lr, seed=args.seed)
    t0 = time.perf_counter()
    train, val = cache_datamodule(policy, dm, wcfg)
    t_cache = time.perf_counter() - t0
    t0 = time.perf_counter()
    fit_head(policy, train, wcfg)
    t_head = time.perf_counter() - t0
    policy.eval()
    ns = dm.norm_stats
    tr, tr0 = per_dim_l1(policy, train, ns)
    if val is None:
        raise SystemExit("the dataset has no validation episodes (data.val_fraction=0): nothing to report")
    va, va0 = per_dim_l1(policy, val, ns)
    dims = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "grip")
    print(f"\ncache {t_cache:.0f} s ({len(train)} + {len(val)} frames), head {t_head:.0f} s ({args.steps} steps x {args.batch})")
    print("| split | " + " | ".join(dims) + " |")
    print("|---|" + "---:|" * len(dims))
    for name, v in (("train", tr), ("train, median predictor", tr0), ("val", va), ("val, median predictor", va0)):
        print(f"| {name} | " + " | ".join(f"{x:.3f}" for x in v) + " |")

    if args.episodes > 0:
        from anchoralign.evaluation.benchmarks import load_benchmark
        from anchoralign.evaluation.runner import evaluate

        sample = dm.train_set[0]
        meta = {**run_meta(dm, sample.images.unsqueeze(0)), "label_space": str(cfg.objective.label_space)}
        run_config = {k: OmegaConf.to_container(cfg[k], resolve=True) if OmegaConf.is_config(cfg[k]) else cfg[k]
                      for k in cfg if k != "hydra"}  # the hydra node does not resolve outside a Hydra app
        export = save_policy(policy, f"{args.out}/export", run_config, ns, meta)
        bench = load_benchmark("tabletop", episodes=args.episodes)
        res = evaluate(str(export), bench, out_dir=f"{args.out}/eval", replan_every=args.replan_every, workers=1,
                       seed=1, progress=True)
        print(f"tabletop: success {res.summary['pooled']:.3f} over {res.summary['episodes']} episodes; "
              f"progress {res.summary.get('progress')}")


if __name__ == "__main__":
    main()
