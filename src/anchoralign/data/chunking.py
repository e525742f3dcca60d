"""A torch Dataset of `Sample`s over any `EpisodeSource`: one time step with its action chunk.

The chunk holds actions t .. t+K-1; indices past the episode's last step are clamped to
it (the edge action repeats, as LeRobot's `delta_timestamps`) and flagged in `is_pad`,
which the loss must respect.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from anchoralign.data.episodes import EpisodeSource
from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import Sample
from anchoralign.data.transforms import ImageAugment, to_float_chw


class ChunkDataset(Dataset):
    """Every step of `episodes` (default all) of `source` as a `Sample`.

    Args:
        source: the episodes.
        norm_stats: normalises proprio and actions (gripper untouched).
        chunk_size: K, the number of future actions per sample (t included).
        episodes: which episodes to use (the DataModule's train/val split).
        augment: image augmentation, or None (evaluation / validation).
        image_size: resize frames to this square size when the dataset's differ.
    """

    def __init__(self, source: EpisodeSource, norm_stats: NormStats, chunk_size: int,
                 episodes: Sequence[int] | None = None, augment: ImageAugment | None = None,
                 image_size: int | None = None):
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.source = source
        self.norm_stats = norm_stats
        self.chunk_size = int(chunk_size)
        self.augment = augment
        self.image_size = image_size
        self.episodes = np.asarray(list(range(source.num_episodes)) if episodes is None else list(episodes),
                                   dtype=np.int64)
        lengths = np.array([source.episode_length(int(e)) for e in self.episodes], dtype=np.int64)
        self._ep_of = np.repeat(self.episodes, lengths)
        self._t_of = np.concatenate([np.arange(n) for n in lengths]) if len(lengths) else np.zeros(0, np.int64)
        # Normalise once up front: arrays are small and every sample re-reads them.
        self._actions = {int(e): norm_stats.normalize_action(source.actions(int(e)).astype(np.float32))
                         for e in self.episodes}
        self._states = {int(e): norm_stats.normalize_proprio(source.states(int(e)).astype(np.float32))
                        for e in self.episodes}
        self._instructions = {int(e): source.instruction(int(e)) for e in self.episodes}

    def __len__(self) -> int:
        return len(self._ep_of)

    def first_frames(self) -> np.ndarray:
        """Dataset indices of each episode's first frame."""
        return np.flatnonzero(self._t_of == 0)

    def strided_frames(self, stride: int) -> np.ndarray:
        """Dataset indices of every `stride`-th frame of each episode, from its first."""
        if int(stride) < 1:
            raise ValueError(f"frame stride must be >= 1, got {stride}")
        return np.flatnonzero(self._t_of % int(stride) == 0)

    def chunk_indices(self, ep: int, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(clamped step indices [K], is_pad [K]) for step t of episode ep."""
        T = self.source.episode_length(ep)
        idx = np.arange(t, t + self.chunk_size)
        return np.minimum(idx, T - 1), idx > T - 1

    def __getitem__(self, i: int) -> Sample:
        ep, t = int(self._ep_of[i]), int(self._t_of[i])
        idx, pad = self.chunk_indices(ep, t)
        images = to_float_chw(self.source.frame_images(ep, t), self.source.camera_names, self.image_size)
        if self.augment is not None:
            images = self.augment(images)
        return Sample(
            images=images,
            instruction=self._instructions[ep],
            proprio=torch.from_numpy(np.ascontiguousarray(self._states[ep][t])),
            actions=torch.from_numpy(np.ascontiguousarray(self._actions[ep][idx])),
            action_is_pad=torch.from_numpy(pad),
            episode_index=ep,
            frame_index=t,
        )
