"""`AnchorAlignDataModule`: any `EpisodeSource` -> train/val loaders of `Batch`es.

Configured from `conf/data/*.yaml`; every argument is a keyword so other formats' configs
(e.g. `data=rlds_libero`) reuse it with their own `source`:

    _target_: anchoralign.data.datamodule.AnchorAlignDataModule
    root: PATH                        # data.root=PATH
    source:                           # called as source(root=Path) in setup()
      _target_: anchoralign.data.lerobot.reader.LeRobotSource
      _partial_: true
      ...reader kwargs...

The dataset is validated eagerly in `setup()` (the source's constructor), so a malformed
dataset fails before the first training step. The normalisation stats are part of the
DataModule's `state_dict()`, which Lightning stores in every checkpoint; resuming restores
them instead of recomputing.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import lightning as pl
import numpy as np
import torch
from torch.utils.data import DataLoader

from anchoralign.data.chunking import ChunkDataset
from anchoralign.data.episodes import EpisodeSource
from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import Batch, Sample, collate
from anchoralign.data.transforms import ImageAugment
from anchoralign.paths import default_data_dir

log = logging.getLogger(__name__)
COLLECT_POLL_S = 10.0  # how often a process waiting for another's demo collection looks for them (s)


def split_episodes(n: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Seeded split by episode: at least one episode each side when n >= 2 and val_fraction > 0."""
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    perm = np.random.default_rng(seed).permutation(n)
    n_val = 0 if val_fraction == 0 or n < 2 else min(n - 1, max(1, int(round(n * val_fraction))))
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


class AugmentCollate:
    """`collate`, then augment the whole batch at once (each image its own draw).

    Batched, the augmentation's ~20 tensor ops run once per batch instead of once per sample,
    about 2x faster on a CPU; it still runs inside the worker processes.
    """

    def __init__(self, augment: ImageAugment):
        self.augment = augment

    def __call__(self, samples: Sequence[Sample]) -> Batch:
        batch = collate(samples)
        batch.images = self.augment(batch.images)
        return batch


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)  # 2 cores: parallelism comes from the workers, not intra-op threads


class AnchorAlignDataModule(pl.LightningDataModule):
    """Train/val loaders over one dataset.

    Args:
        root: dataset directory; ``None`` = ``<checkout>/data/tabletop``. Relative paths are
            relative to the working directory.
        source: ``callable(root=Path) -> EpisodeSource`` (Hydra: a ``_partial_`` target).
        chunk_size: K, the action chunk length (must equal the policy's).
        batch_size: per-device batch size.
        num_workers: train loader workers (2 suits a 2-core laptop); ``val_num_workers`` for val.
        val_fraction: fraction of episodes held out for validation (split by episode, seeded).
        seed: shuffling seed (and the split's, unless `split_seed`).
        split_seed: the train/val split's seed; None = `seed`. The head warm-up reads the split, so a grid
            that shares one warm-up across its seeds fixes it (conf/train.yaml: warmup_seed).
        augment: an `ImageAugment`, a mapping of its kwargs, or ``None`` (no augmentation).
            Applied to the train split only.
        image_size: resize frames to this size if the dataset's differ (``None`` keeps them).
        norm_stats: ``"compute"`` (exact q01/q99 over the whole dataset), ``"stats_json"``
            (the dataset's ``meta/stats.json``; LeRobot only), or a path to a saved NormStats JSON
            (e.g. a pretrained policy's, to finetune in its normalised space).
        collect: kwargs of `anchoralign.data.collect.collect_demos`; when given and ``root``
            holds no dataset, `prepare_data()` collects it there (the embedded default).
        benchmark: the benchmark whose world recorded this data (``conf/benchmark/<name>``), where
            ``train.py`` evaluates after training (train.yaml's ``eval.benchmark`` follows it);
            ``None``: no world this package can roll out in. Reading the data does not use it.
        persistent_workers, prefetch_factor, drop_last: DataLoader knobs.
    """

    def __init__(
        self,
        root: str | Path | None = None,
        source: Callable[..., EpisodeSource] | None = None,
        chunk_size: int = 8,
        batch_size: int = 32,
        num_workers: int = 2,
        val_num_workers: int = 1,
        val_fraction: float = 0.1,
        seed: int = 0,
        split_seed: int | None = None,
        augment: ImageAugment | Mapping[str, Any] | None = None,
        image_size: int | None = None,
        norm_stats: str = "compute",
        collect: Mapping[str, Any] | None = None,
        benchmark: str | None = None,
        persistent_workers: bool = True,
        prefetch_factor: int = 2,
        drop_last: bool = False,
    ):
        super().__init__()
        if source is None:
            raise ValueError("AnchorAlignDataModule needs `source`, e.g. data=tabletop | data=lerobot | data=rlds_libero")
        if batch_size < 1 or num_workers < 0 or val_num_workers < 0:
            raise ValueError("batch_size must be >= 1 and worker counts >= 0")
        self.root = Path(root).expanduser().resolve() if root is not None else default_data_dir() / "tabletop"
        self.source_factory = source
        self.chunk_size = int(chunk_size)
        self.batch_size = int(batch_size)
        self.num_workers = int(num_workers)
        self.val_num_workers = int(val_num_workers)
        self.val_fraction = float(val_fraction)
        self.seed = int(seed)
        self.split_seed = self.seed if split_seed is None else int(split_seed)
        if augment is None or isinstance(augment, ImageAugment):
            self.augment = augment
        else:
            self.augment = ImageAugment(**dict(augment))
        self.image_size = image_size
        self.norm_stats_spec = str(norm_stats)
        self.collect_kwargs = dict(collect) if collect is not None else None
        self.benchmark = None if benchmark is None else str(benchmark)
        self.persistent_workers = persistent_workers
        self.prefetch_factor = prefetch_factor
        self.drop_last = drop_last
        self.source: EpisodeSource | None = None
        self._norm_stats: NormStats | None = None
        self._restored_stats: NormStats | None = None
        self.train_episodes: list[int] = []
        self.val_episodes: list[int] = []
        self.train_set: ChunkDataset | None = None
        self.val_set: ChunkDataset | None = None

    # ------------------------------------------------------------------ hooks
    # collect_demos options that change what the demos are; a dataset collected with other values is stale.
    # Each maps to the summary's value when it lacks the key (a dataset from before the option existed).
    RECIPE_KEYS = {"seed": 0, "image_size": None, "aim_noise": 0.0, "dart_noise": 0.0, "regrasp_fraction": 0.0}

    def prepare_data(self) -> None:
        if self.collect_kwargs is None:
            return
        from anchoralign import holds

        def collected() -> bool:
            return (self.root / "meta" / "info.json").is_file()

        # Two copies of a grid command started together on a fresh clone would otherwise both collect into
        # this folder (~10 min each, and the second rename fails): one collects, the other waits for it.
        lock = self.root.parent / f".{self.root.name}.collecting"
        if collected() or not holds.hold_unless(lock, collected, f"collecting the demos into {self.root}",
                                                      poll_s=COLLECT_POLL_S):
            self._check_collected_recipe()
            return
        try:
            from anchoralign.data.collect import collect_demos

            log.info("no dataset at %s: collecting the embedded tabletop demos there", self.root)
            collect_demos(out=self.root, **self.collect_kwargs)
        finally:
            holds.release(lock)

    def _check_collected_recipe(self) -> None:
        """The dataset at root was collected by `collect_demos` (its summary says so): with the options
        `data.collect` asks for? Training on demos of another recipe would pass silently otherwise."""
        import json

        from anchoralign.data.collect import SUMMARY_FILE

        path = self.root / SUMMARY_FILE
        if not path.is_file():
            return  # not collected here (a converted or downloaded dataset): nothing to compare
        summary = json.loads(path.read_text())
        if summary.get("kind", "demos") != "demos":
            return
        diff = {k: (summary.get(k, d), self.collect_kwargs[k]) for k, d in self.RECIPE_KEYS.items()
                if self.collect_kwargs.get(k) is not None and summary.get(k, d) is not None
                and float(summary.get(k, d)) != float(self.collect_kwargs[k])}
        kept, want = summary.get("episodes_kept"), self.collect_kwargs.get("n_episodes")
        if kept is not None and want is not None and int(kept) != int(want):  # e.g. a folder from an older default
            diff["n_episodes"] = (kept, want)
        if diff:
            said = ", ".join(f"{k}={have} (data.collect.{k}={want})" for k, (have, want) in diff.items())
            raise ValueError(f"the demos at {self.root} were collected with {said}: delete that folder to have "
                             "them collected again with data.collect's options, set data.collect to match, or "
                             "point data.root at another folder")

    def setup(self, stage: str | None = None) -> None:
        if self.source is None:
            self.source = self.source_factory(root=self.root)  # validates the dataset eagerly
            self.train_episodes, self.val_episodes = split_episodes(
                self.source.num_episodes, self.val_fraction, self.split_seed)
        if self._norm_stats is None:
            self._norm_stats = self._restored_stats or self._load_norm_stats()
        self._build_datasets()

    def _load_norm_stats(self) -> NormStats:
        spec = self.norm_stats_spec
        if spec == "compute":
            return NormStats.from_source(self.source)
        if spec == "stats_json":
            from anchoralign.data.lerobot.layout import STATS_PATH
            from anchoralign.data.lerobot.reader import LeRobotSource

            if not isinstance(self.source, LeRobotSource):
                raise ValueError("norm_stats=stats_json needs a LeRobot dataset; use norm_stats=compute")
            s = self.source
            return NormStats.from_lerobot_stats(s.root / STATS_PATH, s.action_key, s.state_key,
                                                s.action_indices, s.state_indices)
        path = Path(spec).expanduser()
        if not path.is_file():
            raise ValueError(f"norm_stats={spec!r}: expected 'compute', 'stats_json' or an existing NormStats JSON file")
        return NormStats.load(path)

    def _build_datasets(self) -> None:
        assert self.source is not None and self._norm_stats is not None
        # Train-split augmentation happens batched in the collate function (AugmentCollate).
        self.train_set = ChunkDataset(self.source, self._norm_stats, self.chunk_size, self.train_episodes,
                                      augment=None, image_size=self.image_size)
        self.val_set = ChunkDataset(self.source, self._norm_stats, self.chunk_size, self.val_episodes,
                                    augment=None, image_size=self.image_size)

    @property
    def norm_stats(self) -> NormStats:
        if self._norm_stats is None:
            raise RuntimeError("norm_stats is available after setup(); call datamodule.setup('fit') first")
        return self._norm_stats

    def _loader(self, ds: ChunkDataset, train: bool, workers: int) -> DataLoader:
        gen = torch.Generator()
        gen.manual_seed(self.seed)
        collate_fn = AugmentCollate(self.augment) if train and self.augment is not None else collate
        return DataLoader(
            ds, batch_size=self.batch_size, shuffle=train, collate_fn=collate_fn, num_workers=workers,
            persistent_workers=self.persistent_workers and workers > 0,
            prefetch_factor=self.prefetch_factor if workers > 0 else None,
            worker_init_fn=_worker_init if workers > 0 else None, generator=gen,
            drop_last=self.drop_last and train and len(ds) >= self.batch_size,
        )

    def train_dataloader(self) -> DataLoader:
        if self.train_set is None:
            self.setup("fit")
        return self._loader(self.train_set, True, self.num_workers)

    def val_dataloader(self) -> DataLoader | list:
        if self.val_set is None:
            self.setup("fit")
        if len(self.val_set) == 0:
            return []
        return self._loader(self.val_set, False, self.val_num_workers)

    # ------------------------------------------------------------------ checkpoint state
    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"train_episodes": list(self.train_episodes), "val_episodes": list(self.val_episodes)}
        if self._norm_stats is not None:
            out["norm_stats"] = self._norm_stats.to_dict()
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if "norm_stats" not in state:
            return
        restored = NormStats.from_dict(state["norm_stats"])
        self._restored_stats = restored
        if self._norm_stats is not None and self._norm_stats.to_dict() != restored.to_dict():
            self._norm_stats = restored
            if self.source is not None:
                self._build_datasets()

    def steps_per_epoch(self) -> int:
        if self.train_set is None:
            self.setup("fit")
        n = len(self.train_set)
        return n // self.batch_size if self.drop_last and n >= self.batch_size else math.ceil(n / self.batch_size)

    @property
    def episodes(self) -> Sequence[int]:
        return self.train_episodes + self.val_episodes
