"""q01/q99 normalisation of actions and proprio (docs/design.md §4), stored with every checkpoint.

    x_hat = clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)

Dims with q01 == q99 (constant in the data) map to 0, and masked-out dims (the action's
gripper) pass through unchanged. Unnormalising inverts the affine map inside the bounds.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence, TypeVar

import numpy as np
import torch

from anchoralign.data.episodes import DatasetFormatError, EpisodeSource
from anchoralign.data.schema import ACTION_DIM, PROPRIO_DIM

EPS = 1e-8
Array = TypeVar("Array", np.ndarray, torch.Tensor)


def _default_action_mask() -> np.ndarray:
    return np.array([True] * (ACTION_DIM - 1) + [False])  # the gripper is not normalised


@dataclass
class NormStats:
    """Bounds per dim; `*_mask[d]` False means dim d passes through untouched."""

    action_q01: np.ndarray
    action_q99: np.ndarray
    proprio_q01: np.ndarray
    proprio_q99: np.ndarray
    action_mask: np.ndarray = field(default_factory=_default_action_mask)
    proprio_mask: np.ndarray = field(default_factory=lambda: np.ones(PROPRIO_DIM, dtype=bool))
    source: str = ""  # where the stats came from, for humans

    def __post_init__(self) -> None:
        for name in ("action_q01", "action_q99", "proprio_q01", "proprio_q99"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        self.action_mask = np.asarray(self.action_mask, dtype=bool)
        self.proprio_mask = np.asarray(self.proprio_mask, dtype=bool)
        for pre, dim in (("action", ACTION_DIM), ("proprio", PROPRIO_DIM)):
            for suf in ("q01", "q99", "mask"):
                v = getattr(self, f"{pre}_{suf}")
                if v.shape != (dim,):
                    raise ValueError(f"NormStats.{pre}_{suf} has shape {v.shape}, expected ({dim},)")
            if not (np.isfinite(getattr(self, f"{pre}_q01")).all() and np.isfinite(getattr(self, f"{pre}_q99")).all()):
                raise ValueError(f"NormStats.{pre} bounds contain NaN/inf (source: {self.source or '?'})")

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_source(cls, source: EpisodeSource, episodes: Sequence[int] | None = None) -> "NormStats":
        """Exact 1%/99% quantiles over every frame of `episodes` (default: all)."""
        eps = range(source.num_episodes) if episodes is None else episodes
        acts = np.concatenate([source.actions(e) for e in eps]).astype(np.float64)
        states = np.concatenate([source.states(e) for e in eps]).astype(np.float64)
        aq = np.quantile(acts, [0.01, 0.99], axis=0)
        sq = np.quantile(states, [0.01, 0.99], axis=0)
        return cls(aq[0], aq[1], sq[0], sq[1], source=f"computed from {source.source_path}")

    @classmethod
    def from_lerobot_stats(cls, path: str | Path, action_key: str = "action", state_key: str = "observation.state",
                           action_indices: Sequence[int] | None = None,
                           state_indices: Sequence[int] | None = None) -> "NormStats":
        """Read q01/q99 from a LeRobot `meta/stats.json` (indices select dims as the reader does)."""
        path = Path(path)
        stats = json.loads(path.read_text())
        vals = {}
        for key, idx, dim in ((action_key, action_indices, ACTION_DIM), (state_key, state_indices, PROPRIO_DIM)):
            if key not in stats:
                raise DatasetFormatError(path, key, f"no stats for this feature (has {sorted(stats)})")
            for q in ("q01", "q99"):
                if q not in stats[key]:
                    raise DatasetFormatError(path, f"{key}.{q}", "quantile missing (older LeRobot stats)",
                                             "use norm_stats=compute to compute the bounds from the data")
                v = np.asarray(stats[key][q], dtype=np.float64).reshape(-1)
                v = v[list(idx)] if idx is not None else v
                if v.shape != (dim,):
                    raise DatasetFormatError(path, f"{key}.{q}", f"has {v.size} dims, expected {dim}")
                vals[(key, q)] = v
        return cls(vals[(action_key, "q01")], vals[(action_key, "q99")], vals[(state_key, "q01")],
                   vals[(state_key, "q99")], source=str(path))

    # ------------------------------------------------------------------ (de)serialise
    def to_dict(self) -> dict[str, Any]:
        return {
            "action_q01": self.action_q01.tolist(), "action_q99": self.action_q99.tolist(),
            "proprio_q01": self.proprio_q01.tolist(), "proprio_q99": self.proprio_q99.tolist(),
            "action_mask": self.action_mask.tolist(), "proprio_mask": self.proprio_mask.tolist(),
            "source": self.source,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NormStats":
        keys = ("action_q01", "action_q99", "proprio_q01", "proprio_q99")
        missing = [k for k in keys if k not in d]
        if missing:
            raise ValueError(f"norm stats dict lacks {missing}")
        kw = {k: d[k] for k in keys}
        for k in ("action_mask", "proprio_mask", "source"):
            if k in d:
                kw[k] = d[k]
        return cls(**kw)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> "NormStats":
        return cls.from_dict(json.loads(Path(path).read_text()))

    # ------------------------------------------------------------------ maps
    def normalize_action(self, x: Array) -> Array:
        return _normalize(x, self.action_q01, self.action_q99, self.action_mask)

    def unnormalize_action(self, x: Array) -> Array:
        return _unnormalize(x, self.action_q01, self.action_q99, self.action_mask)

    def normalize_proprio(self, x: Array) -> Array:
        return _normalize(x, self.proprio_q01, self.proprio_q99, self.proprio_mask)

    def unnormalize_proprio(self, x: Array) -> Array:
        return _unnormalize(x, self.proprio_q01, self.proprio_q99, self.proprio_mask)


def _like(v: np.ndarray, x: Array) -> Array:
    if isinstance(x, torch.Tensor):
        return torch.as_tensor(v, dtype=x.dtype if x.is_floating_point() else torch.float32, device=x.device)
    return v.astype(x.dtype if np.issubdtype(x.dtype, np.floating) else np.float32)


def _normalize(x: Array, lo: np.ndarray, hi: np.ndarray, mask: np.ndarray) -> Array:
    const = (hi == lo) & mask
    scale = np.where(mask & ~const, 2.0 / (hi - lo + EPS), 1.0)
    shift = np.where(mask & ~const, -(2.0 * lo / (hi - lo + EPS)) - 1.0, 0.0)
    clip_lo = np.where(mask, -1.0, -np.inf)
    clip_hi = np.where(mask, 1.0, np.inf)
    keep = np.where(const, 0.0, 1.0)  # constant dims -> 0
    if isinstance(x, torch.Tensor):
        y = x.float() if not x.is_floating_point() else x
        y = y * _like(scale, y) + _like(shift, y)
        y = torch.maximum(torch.minimum(y, _like(clip_hi, y)), _like(clip_lo, y))
        return y * _like(keep, y)
    y = x * _like(scale, x) + _like(shift, x)
    return (np.clip(y, _like(clip_lo, x), _like(clip_hi, x)) * _like(keep, x)).astype(_like(scale, x).dtype)


def _unnormalize(x: Array, lo: np.ndarray, hi: np.ndarray, mask: np.ndarray) -> Array:
    const = (hi == lo) & mask
    scale = np.where(mask & ~const, (hi - lo + EPS) / 2.0, np.where(const, 0.0, 1.0))
    shift = np.where(mask & ~const, (hi - lo + EPS) / 2.0 + lo, np.where(const, lo, 0.0))
    if isinstance(x, torch.Tensor):
        y = x.float() if not x.is_floating_point() else x
        # Inputs outside [-1, 1] are clipped first: the forward map never produces them.
        y = torch.where(torch.as_tensor(mask, device=y.device), y.clamp(-1, 1), y)
        return y * _like(scale, y) + _like(shift, y)
    y = np.where(mask, np.clip(x, -1, 1), x)
    return (y * _like(scale, x) + _like(shift, x)).astype(_like(scale, x).dtype)
