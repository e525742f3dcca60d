"""`eval.py`'s body: resolve the run directory and logger, dispatch, print the table."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from anchoralign import paths

from .results import Results

log = logging.getLogger(__name__)


def _custom_runner(bench: Any):
    """A benchmark config may name its own runner (`runner: module.function`), e.g. vqa."""
    target = bench.get("runner")
    if target is None and str(bench.get("name", "")) == "vqa":
        target = "anchoralign.evaluation.vqa.run_vqa_benchmark"
    if target is None:
        return None
    import importlib

    mod, _, fn = str(target).rpartition(".")
    return getattr(importlib.import_module(mod), fn)


def main(cfg: Any) -> Results | Any:
    from omegaconf import OmegaConf

    bench_cfg = cfg.benchmark
    if cfg.get("num_threads"):  # before any model is built: in-process rollouts (workers=1) run on this process's
        import torch

        torch.set_num_threads(int(cfg.get("num_threads")))
    runner = _custom_runner(bench_cfg)
    if runner is not None:  # e.g. benchmark=vqa: VQA retention (evaluation/vqa.py)
        return runner(cfg)
    # policy= (a served policy's ws:// URL, or a path) takes the place of ckpt=.
    target = cfg.get("policy") or (None if OmegaConf.is_missing(cfg, "ckpt") else cfg.ckpt)
    if target in (None, ""):
        raise ValueError("eval.py needs ckpt=PATH (a Lightning .ckpt or an export folder), ckpt=expert|random, "
                         "or policy=ws://HOST:PORT (a policy served by serve.py)")
    target = str(target)

    from .benchmarks import load_benchmark
    from .runner import evaluate

    from .reference_policies import make_factory

    # Every input check before anything heavy is built: axes/levels/episodes, then the checkpoint.
    bench = load_benchmark(bench_cfg, cfg.get("episodes"))
    policy: Any = target
    if target.startswith(("ws://", "wss://")):
        from anchoralign.serving.client import RemotePolicyFactory

        policy = RemotePolicyFactory(target, cfg.get("api_key"))  # each rollout worker connects itself
        policy(None).close()  # reach the server (and pass its key check) before anything is built
    else:
        make_factory(target)
    run_dir = paths.run_dir(cfg, "outputs/eval/manual", prefer_hydra=True)
    out_dir = run_dir / "eval" / bench.name
    writer = None
    if cfg.get("tensorboard", True):
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run_dir / "tb"))
    try:
        res = evaluate(
            policy,
            bench,
            episodes=cfg.get("episodes"),
            workers=int(cfg.get("workers", 1)),
            out_dir=out_dir,
            logger=writer,
            replan_every=cfg.get("replan_every"),
            videos_per_cell=int(cfg.get("videos_per_cell", 0)),
            max_steps=cfg.get("max_steps"),
            seed=cfg.get("seed"),
            start_method=str(cfg.get("start_method", "spawn")),
            progress=bool(cfg.get("progress", True)),
            measure_alignment=bool(cfg.get("alignment", True)),
        )
    finally:
        if writer is not None:
            writer.close()
    print(res.to_markdown())
    print(f"results: {out_dir / 'results.json'}")
    return res
