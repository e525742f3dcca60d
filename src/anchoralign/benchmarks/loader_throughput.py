"""Data loader throughput: samples/s of the training loader (decode + augment + collate).

    python -m anchoralign.benchmarks.loader_throughput [root=PATH] [batches=60] [batch_size=32] [step_s=0.3,0.5]

`root` defaults to `<checkout>/data/tabletop` when it holds a dataset, else a synthetic
50-episode 64x64 v3.0 set is written to a temp dir. Rows: 2 workers with augmentation (the
training setting), 2 workers without, and the main process alone. "cold" is the first pass
(each worker decodes every episode it touches once), "warm" a second pass over the same
persistent workers (decoded episodes cached). The last column compares with what a training
step of `batch_size` consumes at `step_s` seconds per step.
"""

from __future__ import annotations

import functools
import sys
import tempfile
import time
from pathlib import Path

import torch


def _measure(root: Path, workers: int, augment: bool, batches: int, batch_size: int) -> tuple[float, float]:
    from anchoralign.data.datamodule import AnchorAlignDataModule
    from anchoralign.data.lerobot.reader import LeRobotSource

    dm = AnchorAlignDataModule(root=root, source=functools.partial(LeRobotSource), batch_size=batch_size,
                               num_workers=workers, augment={} if augment else None, val_fraction=0.1)
    dm.setup("fit")
    loader = dm.train_dataloader()
    rates = []
    for _ in range(2):  # cold pass, then warm pass on the same (persistent) workers
        it = iter(loader)
        next(it)  # worker start-up is not throughput
        n, t0 = 0, time.perf_counter()
        for i, b in enumerate(it):
            n += len(b)
            if i + 1 >= batches:
                break
        rates.append(n / (time.perf_counter() - t0))
        del it
    return rates[0], rates[1]


def main(argv: list[str] | None = None) -> None:
    args = dict(a.split("=", 1) for a in (sys.argv[1:] if argv is None else argv))
    torch.set_num_threads(1)
    from anchoralign.paths import default_data_dir

    batches = int(args.get("batches", 60))
    bs = int(args.get("batch_size", 32))
    step_s = [float(x) for x in args.get("step_s", "0.3,0.5").split(",")]
    root = Path(args["root"]) if "root" in args else default_data_dir() / "tabletop"
    tmp = None
    if not (root / "meta" / "info.json").is_file():
        from anchoralign.testing.lerobot import write_synthetic_dataset

        tmp = tempfile.TemporaryDirectory()
        root = Path(tmp.name) / "synthetic"
        print(f"no dataset at the default root: writing a synthetic 50-episode 64x64 set to {root}")
        write_synthetic_dataset(root, n_episodes=50, image_size=64, lengths=(60, 100))
    need = [bs / s for s in step_s]
    print(f"dataset: {root}\nbatch {bs}; a step of {'/'.join(f'{s:g}' for s in step_s)} s consumes "
          f"{'/'.join(f'{n:.0f}' for n in need)} samples/s\n")
    print(f"{'workers':>7} {'augment':>7} {'cold samples/s':>15} {'warm samples/s':>15} {'warm / need':>12}")
    for workers, aug in ((2, True), (2, False), (0, True)):
        cold, warm = _measure(root, workers, aug, batches, bs)
        ratio = "/".join(f"{warm / n:.1f}x" for n in need)
        print(f"{workers:>7} {str(aug):>7} {cold:>15.0f} {warm:>15.0f} {ratio:>12}")
    if tmp is not None:
        tmp.cleanup()


if __name__ == "__main__":
    main()
