"""Policies the evaluation can build by name, and picklable factories for worker processes.

`ckpt=expert`: the env's scripted expert (an upper bound: it reads the true scene, so it shows
which axes the world itself makes hard). `ckpt=random`: uniform random actions (a floor).
`ckpt=PATH`: a Lightning checkpoint or an exported policy folder, through
`anchoralign.models.rollout.load_rollout_policy`.

A factory is called once per worker with that worker's env: `factory(env) -> RolloutPolicy`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anchoralign.data.schema import ACTION_DIM

from .policy_api import RolloutPolicy

BUILTIN = ("expert", "random")


class CheckpointError(ValueError):
    """A checkpoint that is missing or cannot drive the env; raised before any rollout."""


class RandomPolicy:
    """Uniform translation/rotation in [-1, 1] (scaled by `scale`), gripper 0 or 1 at random."""

    def __init__(self, seed: int = 0, chunk_size: int = 1, scale: float = 1.0):
        self.chunk_size = int(chunk_size)
        self.scale = float(scale)
        self._seed = int(seed)
        self._episodes = 0
        self._rng = np.random.default_rng(self._seed)

    def reset(self) -> None:
        self._rng = np.random.default_rng([self._seed, self._episodes])
        self._episodes += 1

    def act_chunk(self, obs) -> np.ndarray:
        a = np.empty((self.chunk_size, ACTION_DIM), np.float32)
        a[:, :6] = self._rng.uniform(-1.0, 1.0, (self.chunk_size, 6)) * self.scale
        a[:, 6] = self._rng.integers(0, 2, self.chunk_size)
        return a


@dataclass
class ExpertFactory:
    name: str = "expert"

    def __call__(self, env: Any) -> RolloutPolicy:
        if not hasattr(env, "make_expert"):
            raise CheckpointError(f"ckpt=expert: the env {type(env).__name__} has no scripted expert")
        return env.make_expert()


@dataclass
class RandomFactory:
    seed: int = 0
    name: str = "random"

    def __call__(self, env: Any) -> RolloutPolicy:
        return RandomPolicy(seed=self.seed)


@dataclass
class CheckpointFactory:
    """Loads in each worker (a path pickles cheaply; a model need not)."""

    path: str
    device: str = "cpu"

    @property
    def name(self) -> str:
        return self.path

    def __call__(self, env: Any) -> RolloutPolicy:
        try:
            from anchoralign.models.rollout import load_rollout_policy
        except ImportError as e:  # pragma: no cover - depends on the models package
            raise CheckpointError(
                f"cannot load {self.path}: anchoralign.models.rollout.load_rollout_policy is unavailable ({e})"
            ) from e
        try:
            policy = load_rollout_policy(self.path, device=self.device)
        except TypeError:
            policy = load_rollout_policy(self.path)
        return policy


@dataclass
class InstanceFactory:
    """Wraps a policy object already in memory (e.g. from train.py's eval_at_end)."""

    policy: Any
    name: str = "in-memory"

    def __call__(self, env: Any) -> RolloutPolicy:
        return self.policy


def check_checkpoint_path(ckpt: str) -> None:
    """A clear error for a missing or unrecognised checkpoint, before anything is built."""
    p = Path(ckpt).expanduser()
    if not p.exists():
        raise CheckpointError(
            f"checkpoint {ckpt!r} does not exist; pass ckpt=PATH to a Lightning .ckpt file or an exported "
            f"policy folder (run dir's export/), or one of the built-ins: {', '.join(BUILTIN)}"
        )
    if p.is_file() and p.suffix != ".ckpt":
        raise CheckpointError(f"checkpoint {ckpt!r} is a file but not a Lightning .ckpt; pass a .ckpt or an export folder")
    if p.is_dir() and not any(p.iterdir()):
        raise CheckpointError(f"checkpoint folder {ckpt!r} is empty; expected an exported policy (safetensors, config, stats)")


def make_factory(ckpt: Any, seed: int = 0, device: str = "cpu"):
    """ckpt: "expert", "random", a path, a ws:// URL of a policy server, a factory, or a policy instance."""
    if isinstance(ckpt, (ExpertFactory, RandomFactory, CheckpointFactory, InstanceFactory)):
        return ckpt
    if isinstance(ckpt, (str, Path)):
        s = str(ckpt)
        if s.startswith(("ws://", "wss://")):  # a policy served by serve.py
            from anchoralign.serving.client import RemotePolicyFactory

            return RemotePolicyFactory(s)
        if s == "expert":
            return ExpertFactory()
        if s == "random":
            return RandomFactory(seed=seed)
        check_checkpoint_path(s)
        return CheckpointFactory(str(Path(s).expanduser().resolve()), device=device)
    if hasattr(ckpt, "act_chunk") and hasattr(ckpt, "chunk_size"):
        return InstanceFactory(ckpt, name=getattr(ckpt, "name", type(ckpt).__name__))
    if callable(ckpt):
        return ckpt
    raise CheckpointError(f"ckpt must be 'expert', 'random', a path or a RolloutPolicy, got {type(ckpt).__name__}")


def validate_policy(policy: Any, obs: Any) -> int:
    """Query once on a real observation: the chunk must be [chunk_size, 7] and finite. Returns K."""
    missing = [a for a in ("chunk_size", "reset", "act_chunk") if not hasattr(policy, a)]
    if missing:
        raise CheckpointError(f"policy {type(policy).__name__} lacks {missing} (see evaluation/policy_api.py)")
    k = int(policy.chunk_size)
    if k < 1:
        raise CheckpointError(f"policy chunk_size must be >= 1, got {k}")
    dim = getattr(policy, "action_dim", ACTION_DIM)
    if dim != ACTION_DIM:
        raise CheckpointError(
            f"the checkpoint predicts {dim}-D actions but this benchmark needs {ACTION_DIM}-D "
            "[dx, dy, dz, droll, dpitch, dyaw, gripper]; it was trained for another robot/dataset"
        )
    policy.reset()
    a = np.asarray(policy.act_chunk(obs))
    if a.ndim != 2 or a.shape[1] != ACTION_DIM or a.shape[0] < 1:
        raise CheckpointError(
            f"policy returned actions of shape {a.shape}; expected [chunk_size, {ACTION_DIM}] "
            "(wrong action dimension: the checkpoint does not match this benchmark)"
        )
    if not np.all(np.isfinite(a)):
        raise CheckpointError("policy returned non-finite actions on the first observation (bad normalisation stats?)")
    policy.reset()
    return a.shape[0]
