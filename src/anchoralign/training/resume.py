"""Which checkpoint a training run starts from: auto-resume, ``ckpt_path=last`` and explicit paths.

Why this exists: on SLURM, hydra-submitit-launcher requeues a preempted or timed-out job by running
the *same Hydra job again* in the *same output directory*, and submitit's USR1 handler pre-empts
Lightning's own HPC checkpoint (``docs/design.md`` §9). Nothing is lost only if the train task
finds ``<output_dir>/checkpoints/last.ckpt`` by itself. A run killed by hand (SIGKILL) and started
again with the same ``hydra.run.dir`` resumes the same way.

How to use it (``training/run.py``), two lines::

    from anchoralign.training.resume import resolve_ckpt_path
    trainer.fit(module, datamodule=datamodule, ckpt_path=resolve_ckpt_path(cfg))

Rules, in order (``cfg.ckpt_path``, ``cfg.auto_resume`` default true, ``cfg.paths.output_dir``):

1. ``ckpt_path`` is a path: that file (an error naming it when it is missing or not a checkpoint).
2. ``ckpt_path=last``: ``<output_dir>/checkpoints/last.ckpt``; if this run directory has none and
   Hydra runs in RUN mode, the newest ``last.ckpt`` of a sibling run directory (the previous runs of
   the same task, ``.../runs/<time>/``), so ``python train.py ... ckpt_path=last`` continues the
   latest run. Never a sibling in MULTIRUN mode: there siblings are other sweep points.
   Nothing found is an error, not a silent fresh start.
3. ``ckpt_path`` null and ``auto_resume`` true: ``<output_dir>/checkpoints/last.ckpt`` when it exists
   (the requeue / restart case), else ``None`` (a fresh run).

A ``last.ckpt`` cut short by a kill during its write is not a valid zip archive (``torch.save``
writes the zip directory last); it is skipped for the newest valid periodic checkpoint of the same
folder, with a warning.

Rank-safety: the function only reads the file system and runs before ``trainer.fit``, when no rank
has written anything yet, so every rank of a DDP job resolves the same path; only rank 0 logs.

Exact continuation (``ExactResume`` callback + ``ResumableDataLoader``): Lightning restores the
weights, optimizer and loop counters, but a plain shuffled ``DataLoader`` restarts its epoch from
the first batch (Lightning warns "your dataloader is not resumable") and its generator from the
first epoch's state, so a resumed run trains on other batches than an uninterrupted one. With the
callback, the order of epoch ``e`` is a function of ``(seed, e)`` only (the loader's generator, and
with ``num_workers=0`` the global torch RNG that in-process augmentation draws from, are re-seeded
at each epoch start), and a run resumed mid-epoch first fetches and discards the batches the
checkpoint had already trained on, so workers' augmentation streams replay too. Loaders rebuilt by
the callback start fresh workers each epoch (persistent workers would carry their RNG across
epochs). Exact when the model itself draws no random numbers while training (true of the default
heads with dropout 0; the flow-matching head samples noise).

Why not torchdata's ``StatefulDataLoader`` (which Lightning 2.6 checkpoints through its
``state_dict``): it saves the sampler position and the workers' base seed, but not the global torch
RNG that in-process augmentation draws from with ``num_workers=0`` (the tests, one-core runs), so
the per-epoch seeding above would stay; Lightning's SIGTERM-in-the-last-batch counter quirk (handled
in ``on_train_start``) is in the loop, not the loader, and would stay too; and it adds a runtime
dependency (torchdata 0.11: torch, requests, urllib3). The loaders are found through the public
``trainer.train_dataloader``.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any, Mapping

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_info, rank_zero_warn
from torch.utils.data import DataLoader, RandomSampler, SequentialSampler

from anchoralign.paths import run_dir

CHECKPOINT_DIR = "checkpoints"
LAST = "last.ckpt"


def _is_complete_checkpoint(path: Path) -> bool:
    """True for a finished ``torch.save`` file (a zip whose central directory was written)."""
    try:
        return path.is_file() and path.stat().st_size > 0 and zipfile.is_zipfile(path)
    except OSError:
        return False


def latest_checkpoint(ckpt_dir: Path) -> Path | None:
    """``ckpt_dir/last.ckpt`` if complete, else the newest complete ``*.ckpt`` there, else None."""
    last = ckpt_dir / LAST
    if _is_complete_checkpoint(last):
        return last
    candidates = sorted(
        (p for p in ckpt_dir.glob("*.ckpt") if p.name != LAST and _is_complete_checkpoint(p)),
        key=lambda p: p.stat().st_mtime,
    )
    if last.exists():
        found = candidates[-1] if candidates else None
        rank_zero_warn(f"{last} is incomplete (killed while being written?); using {found} instead.")
    return candidates[-1] if candidates else None


def _get(cfg: Any, dotted: str, default: Any = None) -> Any:
    node = cfg
    for key in dotted.split("."):
        try:
            node = node.get(key) if hasattr(node, "get") else getattr(node, key)
        except Exception:  # an unresolvable interpolation counts as absent
            return default
        if node is None:
            return default
    return node


def _output_dir(cfg: Any) -> Path:
    try:
        return run_dir(cfg)
    except ValueError:
        raise ValueError("resolve_ckpt_path needs cfg.paths.output_dir (or a running Hydra job) to find checkpoints") from None


def _is_multirun() -> bool:
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    return HydraConfig.initialized() and HydraConfig.get().mode == RunMode.MULTIRUN


def _newest_sibling_last(output_dir: Path) -> Path | None:
    parent = output_dir.parent
    if not parent.is_dir():
        return None
    found = [
        ckpt
        for run in parent.iterdir()
        if run.is_dir() and run.resolve() != output_dir.resolve()
        for ckpt in [latest_checkpoint(run / CHECKPOINT_DIR)]
        if ckpt is not None
    ]
    return max(found, key=lambda p: p.stat().st_mtime) if found else None


def resolve_ckpt_path(cfg: Any, output_dir: str | Path | None = None) -> str | None:
    """The checkpoint ``trainer.fit(ckpt_path=...)`` should get for this run (rules in the module doc)."""
    out = Path(output_dir) if output_dir is not None else _output_dir(cfg)
    requested = _get(cfg, "ckpt_path")
    own = latest_checkpoint(out / CHECKPOINT_DIR)

    if requested is not None and str(requested) != "last":
        path = Path(str(requested)).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"ckpt_path={requested}: no such file. Give an existing .ckpt, 'last', or null.")
        if not _is_complete_checkpoint(path):
            raise ValueError(f"ckpt_path={requested} is not a complete checkpoint (truncated or not a torch.save file).")
        rank_zero_info(f"Resuming from ckpt_path={path}")
        return str(path)

    if requested is not None:  # "last"
        found = own if own is not None else (None if _is_multirun() else _newest_sibling_last(out))
        if found is None:
            raise FileNotFoundError(
                f"ckpt_path=last: no checkpoint in {out / CHECKPOINT_DIR}"
                + ("" if _is_multirun() else f" nor in any run beside it under {out.parent}")
                + ". Point hydra.run.dir at the run to continue, or give ckpt_path=PATH."
            )
        rank_zero_info(f"ckpt_path=last: resuming from {found}")
        return str(found)

    if own is not None and bool(_get(cfg, "auto_resume", True)):
        rank_zero_info(f"Auto-resume: {out} already holds {own.name}; continuing from it.")
        return str(own)
    return None


# --------------------------------------------------------------------------- exact continuation
def epoch_seed(seed: int, epoch: int) -> int:
    """The RNG seed of one epoch: distinct per (seed, epoch), independent of what ran before."""
    return (int(seed) * 1_000_003 + int(epoch) * 7_919 + 17) % (2**63 - 1)


class ResumableDataLoader(DataLoader):
    """A ``DataLoader`` whose epoch order depends only on ``(seed, epoch)`` and that can start mid-epoch.

    ``set_epoch(e)`` picks the epoch; ``skip_next(n)`` makes the next iteration fetch and discard its
    first ``n`` batches (fetching, not index skipping, so worker-side augmentation replays exactly).
    ``seed`` defaults to the seed of the ``generator`` passed in.
    """

    def __init__(self, *args: Any, seed: int | None = None, **kwargs: Any):
        super().__init__(*args, **kwargs)
        if seed is None:
            seed = self.generator.initial_seed() if self.generator is not None else torch.initial_seed()
        self.seed = int(seed)
        self.epoch = 0
        self._skip = 0

    @classmethod
    def from_loader(cls, loader: DataLoader) -> "ResumableDataLoader":
        """The same loader (dataset, batching, workers, generator) as a ResumableDataLoader."""
        if isinstance(loader, cls):
            return loader
        sampler = loader.sampler
        if not isinstance(sampler, (RandomSampler, SequentialSampler)) or loader.batch_sampler is None:
            raise TypeError(
                f"ExactResume can only rebuild loaders made with shuffle=True/False, got sampler "
                f"{type(sampler).__name__}; build the loader as ResumableDataLoader(...) instead"
            )
        gen = loader.generator
        if isinstance(sampler, RandomSampler) and gen is None:
            gen = torch.Generator().manual_seed(torch.initial_seed())
        return cls(
            loader.dataset,
            batch_size=loader.batch_size,
            shuffle=isinstance(sampler, RandomSampler),
            num_workers=loader.num_workers,
            collate_fn=loader.collate_fn,
            pin_memory=loader.pin_memory,
            drop_last=loader.drop_last,
            timeout=loader.timeout,
            worker_init_fn=loader.worker_init_fn,
            multiprocessing_context=loader.multiprocessing_context,
            generator=gen,
            prefetch_factor=loader.prefetch_factor if loader.num_workers > 0 else None,
            # Persistent workers carry their RNG from epoch to epoch, so a resumed run's augmentations
            # would differ; fresh workers per epoch are seeded from (seed, epoch) like the order.
            persistent_workers=False,
        )

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def skip_next(self, n: int) -> None:
        self._skip = max(0, int(n))

    def __iter__(self):  # type: ignore[override]
        s = epoch_seed(self.seed, self.epoch)
        if self.generator is not None:
            self.generator.manual_seed(s)
        if self.num_workers == 0:
            torch.manual_seed(s)  # in-process augmentation draws from the global RNG
        it = super().__iter__()
        skip, self._skip = self._skip, 0
        for _ in range(skip):
            next(it)
        yield from it


def _train_loaders(trainer: "pl.Trainer") -> list[ResumableDataLoader]:
    loaders = trainer.train_dataloader  # one loader, or a list / dict of them (Lightning's CombinedLoader iterables)
    flat = list(loaders.values()) if isinstance(loaders, Mapping) else list(loaders) if isinstance(
        loaders, (list, tuple)) else [] if loaders is None else [loaders]
    return [dl for dl in flat if isinstance(dl, ResumableDataLoader)]


class ExactResume(pl.Callback):
    """Makes a resumed run train on exactly the batches an uninterrupted run would (module doc).

    Add it to the callbacks (``callbacks.exact_resume._target_=anchoralign.training.resume.ExactResume``).
    Loaders the DataModule builds as plain shuffled ``DataLoader``s are rebuilt as
    ``ResumableDataLoader``s; loaders that already are one are used as they are.
    """

    def setup(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule", stage: str) -> None:
        dm = trainer.datamodule
        if stage != "fit" or dm is None or getattr(dm, "_exact_resume", False):
            return
        build = dm.train_dataloader

        def train_dataloader() -> DataLoader:
            return ResumableDataLoader.from_loader(build())

        dm.train_dataloader = train_dataloader  # the hook Lightning calls; the DataModule stays as written
        dm._exact_resume = True

    def on_train_start(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule") -> None:
        loaders = _train_loaders(trainer)
        if not loaders:
            rank_zero_warn("ExactResume: the train loader is not a ResumableDataLoader; a resumed run will not be exact")
            return
        fit = trainer.fit_loop
        epoch = fit.epoch_progress.current.processed
        batches = fit.epoch_loop.batch_progress.current  # this epoch's counters
        # Batches of this epoch that the restored checkpoint already trained on (0 for a fresh run).
        done = batches.processed if fit.restarting else 0
        if fit.restarting and batches.completed == batches.processed >= trainer.num_training_batches:
            # Saved by ModelCheckpoint(save_on_exception) on a SIGTERM in an epoch's last batch: Lightning
            # 2.6 moves on to the next epoch but keeps the old batch count, and would cut that epoch
            # to one batch. Start the new epoch's count at zero, as an uninterrupted run does.
            fit.epoch_loop.batch_progress.reset_on_run()
        if not 0 < done < trainer.num_training_batches:
            done = 0  # fresh run, or the checkpoint closed its epoch: the next epoch starts clean
        for dl in loaders:
            dl.set_epoch(epoch)
            dl.skip_next(done)
        if done:
            rank_zero_info(f"ExactResume: epoch {epoch} resumes after batch {done}; fetching and discarding {done} batch(es)")

    def on_train_epoch_start(self, trainer: "pl.Trainer", pl_module: "pl.LightningModule") -> None:
        for dl in _train_loaders(trainer):
            dl.set_epoch(trainer.fit_loop.epoch_progress.current.processed)
            dl.skip_next(0)
