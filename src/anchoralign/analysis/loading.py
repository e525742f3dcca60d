"""What the analyses read: trained policies with their stats, the pretrained reference VLM,
and a fixed, seeded evaluation set of dataset frames.

`ckpt` of `analyze.py` is one path or several (a list, or a ``{name: path}`` mapping) so
that checkpoints are compared side by side in one table and one plot.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np
import torch

from anchoralign.data.chunking import ChunkDataset
from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import Batch, collate


@dataclass
class LoadedModel:
    """A trained policy as the analyses see it."""

    name: str
    policy: Any  # anchoralign.models.policy.VLAPolicy
    norm_stats: NormStats
    config: Any = None  # the run's resolved config (DictConfig), when known
    pretrained_backbone: Callable[[], Any] | None = None  # builds the pretrained VLM (the CKA reference)
    path: str = ""
    rollout: Any = None  # the RolloutPolicy (models/rollout.py) acting in envs, when loaded from disk
    meta: dict = field(default_factory=dict)  # cameras, image size, eval crop

    @property
    def crop_area(self) -> float | None:
        c = self.meta.get("crop_area")
        return float(c) if c and float(c) < 1 else None

    @property
    def backbone(self):
        return self.policy.backbone


def model_specs(ckpt: Any) -> list[tuple[str, str]]:
    """(name, path) pairs from a path, a list of paths, or a {name: path} mapping."""
    if ckpt is None or (isinstance(ckpt, str) and ckpt in ("", "???")):
        raise ValueError("analyze.py needs ckpt=PATH (a Lightning .ckpt or an exported policy folder); "
                         "several: ckpt='{bc: PATH_A, anchor_align: PATH_B}'")
    if isinstance(ckpt, (str, Path)):
        return [(_default_name(str(ckpt)), str(ckpt))]
    if isinstance(ckpt, Mapping):
        return [(str(k), str(v)) for k, v in ckpt.items()]
    if isinstance(ckpt, Sequence):
        names = [_default_name(str(p)) for p in ckpt]
        if len(set(names)) < len(names):
            names = [f"{n}#{i}" for i, n in enumerate(names)]
        return list(zip(names, [str(p) for p in ckpt]))
    raise ValueError(f"ckpt must be a path, a list of paths or a mapping name -> path (got {type(ckpt).__name__})")


def _default_name(path: str) -> str:
    """The experiment's name when the run directory tells it, else the run directory's name."""
    p = Path(path).expanduser()
    run = p.parent.parent if p.suffix == ".ckpt" else (p.parent if p.name == "export" else p)
    overrides = run / ".hydra" / "overrides.yaml"
    if overrides.is_file():
        for line in overrides.read_text().splitlines():
            line = line.strip("- '\"")
            if line.startswith("+experiment=") or line.startswith("experiment="):
                return line.split("=", 1)[1]
    return run.name or p.stem


def load_model(name: str, path: str, device: str = "cpu") -> LoadedModel:
    """A `.ckpt` or `export/` folder through the one policy loader (`models.artefact.load_policy`),
    plus the run's resolved config (for the pretrained reference VLM and the dataset)."""
    from omegaconf import OmegaConf

    from anchoralign.models.artefact import load_policy
    from anchoralign.models.rollout import VLARolloutPolicy

    lp = load_policy(path, device=device)
    if not hasattr(lp.policy, "backbone"):
        raise ValueError(f"{path} holds a policy without a VLM ({type(lp.policy).__name__}, +experiment=cnn_baseline): "
                         "the analyses read a VLM's states and answers; roll it out with eval.py instead")
    ro = VLARolloutPolicy(lp.policy, lp.norm_stats, lp.meta, device=device, name=str(path))
    cfg = OmegaConf.create(lp.run_config) if lp.run_config else None
    factory = _backbone_factory(cfg, device) if cfg is not None and cfg.get("backbone") is not None else None
    return LoadedModel(name=name, policy=ro.policy.eval(), norm_stats=ro.norm_stats, config=cfg,
                       pretrained_backbone=factory, path=str(path), rollout=ro, meta=dict(lp.meta))


def read_run_config(path: str):
    """The resolved run config stored with a checkpoint (`anchoralign` payload) or an export
    (read as data: a `.ckpt` through the weights-only unpickler, nothing instantiated)."""
    from omegaconf import OmegaConf

    from anchoralign.models.artefact import CKPT_KEY, read_checkpoint

    p = Path(path).expanduser()
    if p.is_dir():
        f = p / "config.yaml"
        return OmegaConf.load(f) if f.is_file() else None
    payload = read_checkpoint(p).get(CKPT_KEY) or {}
    return OmegaConf.create(payload["config"]) if payload.get("config") else None


def _backbone_factory(cfg: Any, device: str) -> Callable[[], Any]:
    """The pretrained VLM the run started from, through the loader's allowlisted builders (a config
    read from a file never names what gets imported). Needs the pretrained weights where the config
    points; `pretrained_reference` falls back to adapters-off when they are not on this machine."""
    def build():
        from anchoralign.models.artefact import build_backbone_from_run_config

        return build_backbone_from_run_config(cfg.backbone).eval().to(device)

    return build


def pretrained_reference(model: LoadedModel):
    """The pretrained VLM for `model`: built from its config, else its own backbone with the
    LoRA adapters disabled (exact only when the adapters were never merged)."""
    if model.pretrained_backbone is not None:
        from anchoralign.models.artefact import PolicyLoadError

        try:
            return model.pretrained_backbone(), "pretrained"
        except (FileNotFoundError, PolicyLoadError) as e:
            # A portable export analysed on a machine without the pretrained weights: its LoRA'd
            # backbone with the adapters off is that VLM (exact while they were never merged).
            import logging

            logging.getLogger(__name__).warning("%s: pretrained VLM not buildable here (%s); using the policy's "
                                                "backbone with its adapters disabled", model.name, e)
    return _AdaptersOff(model.backbone), "adapters_disabled"


class _AdaptersOff(torch.nn.Module):
    """The same backbone, called with its adapters disabled."""

    def __init__(self, backbone):
        super().__init__()
        self.inner = backbone

    def forward(self, *args, **kwargs):
        with self.inner.adapters_disabled():
            return self.inner(*args, **kwargs)


def random_init_copy(backbone, seed: int = 0):
    """Same architecture, fresh random weights (every submodule's own reset; the CKA sanity check)."""
    clone = copy.deepcopy(backbone)
    g = torch.random.fork_rng()
    with g:
        torch.manual_seed(seed)
        for m in clone.modules():
            if hasattr(m, "reset_parameters"):
                m.reset_parameters()
            elif hasattr(m, "weight") and isinstance(getattr(m, "weight"), torch.nn.Parameter) and m.weight.ndim == 1:
                with torch.no_grad():  # RMSNorm-style scales without a reset method
                    m.weight.normal_(1.0, 0.5)
    return clone.eval()


# ----------------------------------------------------------------------------- evaluation frames

@dataclass
class EvalSet:
    """A fixed, seeded set of (episode, frame) rows of one dataset, served as `Batch`es."""

    dataset: ChunkDataset
    rows: np.ndarray  # flat ChunkDataset indices
    episodes: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # episode of each row

    crop_area: float | None = None  # the policy's evaluation centre crop (as its rollouts see images)

    def batches(self, batch_size: int, device: str = "cpu") -> Iterator[Batch]:
        for i in range(0, len(self.rows), batch_size):
            b = collate([self.dataset[int(r)] for r in self.rows[i: i + batch_size]])
            yield eval_view(b, self.crop_area).to(device)

    def __len__(self) -> int:
        return len(self.rows)


def eval_view(batch: Batch, crop_area: float | None) -> Batch:
    """Dataset frames as the policy sees them at evaluation (its centre crop, when trained with crops)."""
    if crop_area:
        from anchoralign.data.transforms import center_crop_resize

        batch.images = center_crop_resize(batch.images, crop_area)
    return batch


def build_eval_set(source, norm_stats: NormStats, chunk_size: int, episodes: Sequence[int] | None = None,
                   frames_per_episode: int | None = 16, seed: int = 0, image_size: int | None = None,
                   crop_area: float | None = None) -> EvalSet:
    eps = list(range(source.num_episodes)) if episodes is None else [int(e) for e in episodes]
    if not eps:
        raise ValueError("the evaluation set has no episodes")
    ds = ChunkDataset(source, norm_stats, chunk_size, episodes=eps, image_size=image_size)
    rows, row_eps, start = [], [], 0
    rng = np.random.default_rng(seed)
    for e in eps:
        T = source.episode_length(e)
        idx = np.arange(T)
        if frames_per_episode is not None and T > frames_per_episode:
            idx = np.sort(rng.choice(T, size=frames_per_episode, replace=False))
        rows.append(start + idx)
        row_eps.append(np.full(len(idx), e))
        start += T
    return EvalSet(ds, np.concatenate(rows).astype(np.int64), np.concatenate(row_eps).astype(np.int64), crop_area)


def select_episodes(source, which: str = "all", max_episodes: int | None = None, seed: int = 0,
                    datamodule=None) -> list[int]:
    """Episodes for an analysis: all, or the run's train/val side. The split is the one the run trained on:
    `datamodule` (open_source's, from the checkpoint's data config) holds its val_fraction and split_seed;
    the analysis `seed` only draws the `max_episodes` subset."""
    from anchoralign.data.datamodule import split_episodes

    n = source.num_episodes
    if which == "all":
        eps = list(range(n))
    elif which in ("val", "train"):
        if datamodule is None:
            raise ValueError("analysis episodes=val|train needs the run's data config (its split); "
                             "pass the datamodule open_source returned")
        tr, va = split_episodes(n, datamodule.val_fraction, datamodule.split_seed)
        eps = va if which == "val" else tr
    else:
        raise ValueError(f"analysis episodes must be all | val | train (got '{which}')")
    if max_episodes is not None and len(eps) > int(max_episodes):
        eps = sorted(np.random.default_rng(seed).choice(eps, size=int(max_episodes), replace=False).tolist())
    return eps


# ----------------------------------------------------------------------------- datasets and models from config

def open_source(data_cfg: Any):
    """The EpisodeSource a `conf/data/*.yaml` node describes (no statistics, no collection)."""
    from hydra.utils import instantiate

    if data_cfg is None:
        raise ValueError("no dataset: pass data=tabletop (or any conf/data option), or use a checkpoint "
                         "whose config names its dataset")
    dm = instantiate(data_cfg)
    info = Path(dm.root) / "meta" / "info.json"
    if dm.collect_kwargs is not None and not info.is_file():
        raise FileNotFoundError(f"no dataset at {dm.root}; collect it first with `python collect.py` "
                                "(or point data.root at an existing dataset)")
    return dm.source_factory(root=dm.root), dm


def load_models(ckpt: Any, device: str = "cpu") -> list[LoadedModel]:
    return [load_model(name, path, device) for name, path in model_specs(ckpt)]


def data_config_for(models: Sequence[LoadedModel], data: Any):
    """The dataset to analyse: the `data` override, else the first model's training dataset."""
    if data is not None:
        return data
    for m in models:
        if m.config is not None and m.config.get("data") is not None:
            return m.config.data
    return None
