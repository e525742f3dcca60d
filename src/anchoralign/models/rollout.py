"""A trained policy acting in an env: the `RolloutPolicy` that evaluation drives.

Observation -> float CHW images (the training cameras and size; the centre crop that matches
the training random crop, as VLA-Adapter's eval) + normalised proprio -> normalised chunk ->
de-normalised with the stored NormStats -> gripper thresholded at 0.5 (1 = closed). The whole
chunk is executed open-loop (K actions per query) or only its first `replan_every`.

Loads from a Lightning `.ckpt` (the `anchoralign` payload: resolved config, norm stats, meta)
or from an `export/` folder (`model.safetensors`, `config.yaml`, `norm_stats.json`, `meta.json`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import ACTION_DIM, CAMERAS
from anchoralign.objectives.labels import DIRECTION_WORDS

EXPORT_FILES = ("model.safetensors", "config.yaml", "norm_stats.json", "meta.json")


class PolicyLoadError(ValueError):
    """A checkpoint/export that cannot drive an env; the message says what is missing and what to do."""


class VLARolloutPolicy:
    def __init__(self, policy, norm_stats: NormStats | None, meta: dict | None = None, replan_every: int | None = None,
                 gripper_threshold: float = 0.5, device: str = "cpu", name: str = "vla"):
        if norm_stats is None:
            raise PolicyLoadError("the policy has no normalisation stats: it cannot de-normalise its actions; "
                                  "load a checkpoint/export written by train.py (they carry norm_stats)")
        dim = int(getattr(policy.action_head, "action_dim", ACTION_DIM))
        if dim != ACTION_DIM:
            raise PolicyLoadError(f"the policy predicts {dim}-D actions; rollouts need {ACTION_DIM}-D "
                                  "[dx, dy, dz, droll, dpitch, dyaw, gripper]")
        self.policy = policy.to(device).eval()
        self.norm_stats = norm_stats
        self.meta = dict(meta or {})
        self.device = device
        self.name = name
        self.action_dim = dim
        K = int(policy.chunk_size)
        if replan_every is not None and not 1 <= int(replan_every) <= K:
            raise ValueError(f"replan_every must be in [1, {K}] (the chunk size) or null, got {replan_every}")
        self.execute = K if replan_every is None else int(replan_every)
        self.chunk_size = self.execute  # actions returned per query
        self.full_chunk_size = K
        self.gripper_threshold = float(gripper_threshold)
        self.cameras = tuple(self.meta.get("cameras") or CAMERAS[: policy.backbone.num_cameras])
        self.image_size = self.meta.get("image_size")
        self.crop_area = self.meta.get("crop_area")
        self._dir_tokens = None
        # The evaluation labels executed chunks with `normalize_actions` when the policy has it, else on
        # the env actions themselves: offer it only when the labels were trained in normalised space.
        if self.meta.get("label_space", "raw") == "normalized":
            self.normalize_actions = self._normalize_actions

    def reset(self) -> None:  # stateless between queries: every chunk starts from the current observation
        pass

    # --- observation -> model inputs ---------------------------------------------------------
    def _inputs(self, obs) -> tuple[torch.Tensor, list[str], torch.Tensor]:
        from anchoralign.data.transforms import center_crop_resize, to_float_chw

        missing = [c for c in self.cameras if c not in obs.images]
        if missing:
            raise PolicyLoadError(f"observation lacks cameras {missing} (has {sorted(obs.images)}); the policy was "
                                  f"trained on {list(self.cameras)}")
        images = to_float_chw(obs.images, self.cameras, self.image_size)
        if self.crop_area and float(self.crop_area) < 1:
            images = center_crop_resize(images, float(self.crop_area))
        proprio = torch.as_tensor(self.norm_stats.normalize_proprio(np.asarray(obs.proprio, dtype=np.float32)))
        return images[None].to(self.device), [obs.instruction], proprio[None].float().to(self.device)

    @torch.no_grad()
    def act_chunk(self, obs) -> np.ndarray:
        images, instr, proprio = self._inputs(obs)
        a = self.policy.predict_actions(images, instr, proprio)[0].float().cpu().numpy()
        a = np.asarray(self.norm_stats.unnormalize_action(a), dtype=np.float32)
        a[:, -1] = (a[:, -1] > self.gripper_threshold).astype(np.float32)
        return a[: self.execute]

    def _normalize_actions(self, chunk: np.ndarray) -> np.ndarray:
        """De-normalised env actions -> the normalised space (when the direction labels live there)."""
        return np.asarray(self.norm_stats.normalize_action(np.asarray(chunk, dtype=np.float32)))

    @torch.no_grad()
    def diagnose(self, obs) -> int | None:
        """The language reading of the pre-action state: argmax over the six direction words of
        W_lm·W_proj·h_pre, as a class id in DIRECTION_WORDS order."""
        if self._dir_tokens is None:
            try:
                self._dir_tokens = torch.tensor([self.policy.backbone.token_id(w) for w in DIRECTION_WORDS])
            except ValueError:
                return None
        images, instr, proprio = self._inputs(obs)
        logits = self.policy.predict_direction(images, instr, proprio)[0]
        return int(logits[self._dir_tokens.to(logits.device)].argmax())


def _to_container(cfg: Any) -> Any:
    from omegaconf import DictConfig, OmegaConf

    return OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg


def _policy_from_config(config: dict):
    from omegaconf import OmegaConf

    from anchoralign.models.policy import build_policy

    if not config or "backbone" not in config or "action_head" not in config:
        raise PolicyLoadError("the checkpoint carries no resolved run config (backbone/action_head); it was not written "
                              "by train.py: retrain, or export with anchoralign.training.export")
    return build_policy(OmegaConf.create(config))


def load_rollout_policy(path, device: str = "cpu", replan_every: int | None = None, **kw) -> VLARolloutPolicy:
    p = Path(path).expanduser()
    if not p.exists():
        raise PolicyLoadError(f"{p} does not exist: pass a Lightning .ckpt or an export/ folder of a train.py run")
    if p.is_dir():
        return _load_export(p, device, replan_every, **kw)
    return _load_ckpt(p, device, replan_every, **kw)


def _load_ckpt(p: Path, device: str, replan_every, **kw) -> VLARolloutPolicy:
    from anchoralign.training.module import CKPT_KEY

    ckpt = torch.load(p, map_location="cpu", weights_only=False)
    payload = ckpt.get(CKPT_KEY)
    if payload is None:
        raise PolicyLoadError(f"{p} has no '{CKPT_KEY}' payload (config + norm stats): not an AnchorAlign checkpoint")
    if not payload.get("norm_stats"):
        raise PolicyLoadError(f"{p} carries no normalisation stats: it cannot de-normalise actions; retrain with "
                              "train.py or load its export/ folder")
    if int(payload.get("action_dim", ACTION_DIM)) != ACTION_DIM:
        raise PolicyLoadError(f"{p} predicts {payload['action_dim']}-D actions; rollouts need {ACTION_DIM}-D")
    policy = _policy_from_config(payload["config"])
    sd = {k[len("policy."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("policy.")}
    missing, unexpected = policy.load_state_dict(sd, strict=False)
    if missing or unexpected:
        raise PolicyLoadError(f"{p}: weights do not match the config's policy (missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]})")
    return VLARolloutPolicy(policy, NormStats.from_dict(payload["norm_stats"]), payload.get("meta"),
                            replan_every=replan_every, device=device, name=str(p), **kw)


def _load_export(p: Path, device: str, replan_every, **kw) -> VLARolloutPolicy:
    from omegaconf import OmegaConf
    from safetensors.torch import load_model

    missing = [f for f in EXPORT_FILES if not (p / f).is_file()]
    if missing:
        raise PolicyLoadError(f"export folder {p} lacks {missing}; an export holds {list(EXPORT_FILES)} "
                              "(written by train.py at the end of training)")
    config = OmegaConf.to_container(OmegaConf.load(p / "config.yaml"), resolve=True)
    meta = json.loads((p / "meta.json").read_text())
    if int(meta.get("action_dim", ACTION_DIM)) != ACTION_DIM:
        raise PolicyLoadError(f"{p} predicts {meta['action_dim']}-D actions; rollouts need {ACTION_DIM}-D")
    policy = _policy_from_config(config)
    mk, unexp = load_model(policy, str(p / "model.safetensors"), strict=False)
    if mk or unexp:
        raise PolicyLoadError(f"{p}/model.safetensors does not match config.yaml's policy (missing {list(mk)[:5]}, "
                              f"unexpected {list(unexp)[:5]})")
    return VLARolloutPolicy(policy, NormStats.load(p / "norm_stats.json"), meta, replan_every=replan_every,
                            device=device, name=str(p), **kw)
