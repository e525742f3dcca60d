"""Reader throughput on a LIBERO-sized fixture (256×256 JPEG frames, two cameras); prints a table.

    python -m anchoralign.benchmarks.rlds_reader [--episodes 8] [--steps 120] [--size 256]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from anchoralign.data.rlds import tfrecord as tfr
from anchoralign.data.rlds.example import parse_example
from anchoralign.testing.rlds import write_libero_rlds
from anchoralign.data.rlds.reader import RLDSEpisodeSource


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _loader_row(builder_dir: Path, n_batches: int) -> tuple[str, float, str]:
    """Samples/s of the train loader configured by conf/data/rlds_libero.yaml (64 px, augmentation, 2 workers)."""
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from anchoralign.paths import conf_dir

    cfg = OmegaConf.load(conf_dir() / "data" / "rlds_libero.yaml")
    cfg.root = str(builder_dir)
    dm = instantiate(cfg)
    dm.setup("fit")
    it = iter(dm.train_dataloader())
    next(it)  # worker start-up is not throughput
    t0 = time.perf_counter()
    n = 0
    for _ in range(n_batches):
        try:
            n += len(next(it))
        except StopIteration:
            it = iter(dm.train_dataloader())
    t = time.perf_counter() - t0
    return (f"train loader: bs {cfg.batch_size}, {cfg.num_workers} workers, aug", t, f"{n / t:.0f} samples/s")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=120)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--samples", type=int, default=400, help="random frame reads")
    ap.add_argument("--loader-batches", type=int, default=20,
                    help="batches of 32 through data=rlds_libero (augmentation on, 2 workers); 0 skips")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["ANCHORALIGN_CACHE_DIR"] = str(Path(tmp) / "cache")
        half = args.episodes // 2
        fx = write_libero_rlds(tmp, episode_lengths=[args.steps] * args.episodes,
                               shard_sizes=[half, args.episodes - half], image_size=args.size)
        nbytes = sum(p.stat().st_size for p in fx.shard_paths)
        steps = args.episodes * args.steps
        rows = []
        t = _timed(lambda: [list(tfr.iter_records(p)) for p in fx.shard_paths])
        rows.append(("read + CRC, all records", t, f"{nbytes / t / 2**20:.0f} MB/s"))
        recs = [r for p in fx.shard_paths for r in tfr.iter_records(p)]
        t = _timed(lambda: [parse_example(r) for r in recs])
        rows.append(("protobuf parse, all episodes", t, f"{args.episodes / t:.0f} episodes/s"))
        src = None

        def build():
            nonlocal src
            src = RLDSEpisodeSource(fx.builder_dir, cache_episodes=4)

        t = _timed(build)
        rows.append(("open (layout + offset index)", t, f"{len(fx.shard_paths)} shards"))
        t = _timed(lambda: src.episode_length(0))
        rows.append(("first pass: actions/states/lengths", t, f"{args.episodes / t:.1f} episodes/s, "
                                                              f"{steps / t:.0f} steps/s"))
        t = _timed(lambda: RLDSEpisodeSource(fx.builder_dir).episode_length(0))
        rows.append(("reopen with numeric cache", t, ""))
        t = _timed(lambda: [src.frame_images(e, s) for e in range(args.episodes) for s in range(args.steps)])
        rows.append(("frames, sequential (2 cams)", t, f"{steps / t:.0f} steps/s"))
        rng = np.random.default_rng(0)
        picks = [(int(rng.integers(args.episodes)), int(rng.integers(args.steps))) for _ in range(args.samples)]
        fresh = RLDSEpisodeSource(fx.builder_dir, cache_episodes=1)
        fresh.episode_length(0)
        t = _timed(lambda: [fresh.frame_images(e, s) for e, s in picks])
        rows.append(("frames, random episode (cache 1)", t, f"{len(picks) / t:.0f} steps/s"))
        small = RLDSEpisodeSource(fx.builder_dir, cache_episodes=1, decode_size=64)
        t = _timed(lambda: [small.frame_images(e, s) for e, s in picks])
        rows.append(("  same, decode_size=64 (JPEG draft)", t, f"{len(picks) / t:.0f} steps/s"))
        if args.loader_batches:
            rows.append(_loader_row(fx.builder_dir, args.loader_batches))
        print(f"fixture: {args.episodes} episodes x {args.steps} steps, {args.size}px JPEG x2 cams, "
              f"{nbytes / 2**20:.1f} MB in {len(fx.shard_paths)} shards")
        print(f"{'what':38s} {'seconds':>9s}  rate")
        for name, sec, rate in rows:
            print(f"{name:38s} {sec:9.3f}  {rate}")


if __name__ == "__main__":
    main()
