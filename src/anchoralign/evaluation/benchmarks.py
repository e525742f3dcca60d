"""Benchmark definitions from config (`conf/benchmark/<name>.yaml`).

A benchmark names an env factory (`env._target_`, built once per worker), the suites, and per axis
the levels to run; every suite × axis × level is one cell of `episodes_per_cell` episodes. The clean
scene of episode k is the same in every cell (seeded by suite and k), so cells are paired.
"""

from __future__ import annotations

import importlib
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from anchoralign.paths import conf_dir

CONF_BENCHMARK_DIR = conf_dir() / "benchmark"


class BenchmarkError(ValueError):
    """A benchmark config that cannot run (unknown name, axis or level, missing package)."""


@dataclass(frozen=True)
class CellSpec:
    suite: str
    axis: str
    level: int

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.suite, self.axis, self.level)


@dataclass
class BenchmarkSpec:
    name: str
    env: dict[str, Any]  # Hydra node with _target_: called in each worker
    suites: list[str]
    axes: dict[str, list[int]]
    episodes_per_cell: int = 10
    seed: int = 0
    axis_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    requires: list[str] = field(default_factory=list)  # python modules that must import
    install_hint: str = ""
    valid_axes: tuple[str, ...] | None = None  # None: every registered perturbation axis

    def __post_init__(self):
        self.validate()

    # ---- checks that must fail before any rollout ---------------------------------------------
    def validate(self) -> None:
        from anchoralign.sim.perturbations import AXES, MAX_LEVEL

        if not self.suites:
            raise BenchmarkError(f"benchmark {self.name!r} lists no suites")
        if not self.axes:
            raise BenchmarkError(f"benchmark {self.name!r} lists no axes")
        if int(self.episodes_per_cell) < 1:
            raise BenchmarkError(f"episodes per cell must be >= 1, got {self.episodes_per_cell}")
        allowed = self.valid_axes or tuple(AXES)
        for axis, levels in self.axes.items():
            if axis not in allowed:
                raise BenchmarkError(
                    f"benchmark {self.name!r}: unknown axis {axis!r}; this benchmark supports: {', '.join(allowed)}"
                )
            if isinstance(levels, (int, np.integer)):
                raise BenchmarkError(f"axis {axis!r}: levels must be a list, e.g. [1, 3, 5], got {levels!r}")
            if not levels:
                raise BenchmarkError(f"axis {axis!r}: no levels given")
            for lv in levels:
                if isinstance(lv, bool) or not isinstance(lv, (int, np.integer)) or not 0 <= int(lv) <= MAX_LEVEL:
                    raise BenchmarkError(f"axis {axis!r}: level {lv!r} is not an integer in 0..{MAX_LEVEL}")
                if axis == "clean" and int(lv) != 0:
                    raise BenchmarkError(f"axis 'clean' has only level 0, got {lv!r}")
        for opt_axis in self.axis_options:
            if opt_axis not in allowed:
                raise BenchmarkError(f"axis_options names unknown axis {opt_axis!r}")

    def check_requirements(self) -> None:
        """Fails at once, naming what to install, when a simulator package is absent."""
        for mod in self.requires:
            try:
                importlib.import_module(mod)
            except Exception as e:
                hint = self.install_hint or f"pip install {mod}"
                raise BenchmarkError(
                    f"benchmark {self.name!r} needs the Python package {mod!r}, which is not importable here "
                    f"({type(e).__name__}: {e}). Install it: {hint}"
                ) from e

    # ---- cells and episodes ---------------------------------------------------------------------
    @property
    def cells(self) -> list[CellSpec]:
        return [CellSpec(s, a, int(lv)) for s in self.suites for a, lvs in self.axes.items() for lv in lvs]

    def episode_seed(self, suite: str, episode: int) -> int:
        ss = np.random.SeedSequence([int(self.seed), zlib.crc32(suite.encode()), int(episode)])
        return int(ss.generate_state(1)[0] & 0x7FFFFFFF)

    def make_env(self):
        from hydra.utils import instantiate

        return instantiate(self.env, _convert_="all")


def _plain(node: Any) -> Any:
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(node, (DictConfig, ListConfig)):
            return OmegaConf.to_container(node, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return node


def _load_with_defaults(path: Path, depth: int = 0):
    """OmegaConf.load plus the group-relative `defaults` list (`- tabletop`, `- _self_`) that
    Hydra would compose, so a benchmark can be loaded by name outside a Hydra app."""
    from omegaconf import OmegaConf

    if depth > 8:
        raise BenchmarkError(f"benchmark defaults nest too deep at {path}")
    own = OmegaConf.load(path)
    defaults = list(own.pop("defaults", []) or [])
    if "_self_" not in defaults:
        defaults.append("_self_")
    parts = []
    for d in defaults:
        if d == "_self_":
            parts.append(own)
        else:
            parent = path.parent / f"{d}.yaml"
            if not parent.exists():
                raise BenchmarkError(f"{path.name}: defaults entry {d!r} has no file {parent}")
            parts.append(_load_with_defaults(parent, depth + 1))
    return OmegaConf.merge(*parts)


def available_benchmarks() -> list[str]:
    return sorted(p.stem for p in CONF_BENCHMARK_DIR.glob("*.yaml"))


def load_benchmark(cfg: Any, episodes: int | None = None) -> BenchmarkSpec:
    """From a BenchmarkSpec, a mapping (the composed `benchmark` node) or a benchmark name."""
    if isinstance(cfg, BenchmarkSpec):
        spec = cfg
    else:
        if isinstance(cfg, (str, Path)):
            path = CONF_BENCHMARK_DIR / f"{cfg}.yaml"
            if not path.exists():
                raise BenchmarkError(
                    f"unknown benchmark {str(cfg)!r}; choose one of: {', '.join(available_benchmarks())}"
                )
            cfg = _load_with_defaults(path)
        d = _plain(cfg)
        if not isinstance(d, Mapping):
            raise BenchmarkError(f"benchmark config must be a mapping, got {type(d).__name__}")
        d = {k: v for k, v in d.items() if k != "defaults"}
        known = {"name", "env", "suites", "axes", "episodes_per_cell", "seed", "axis_options", "requires", "install_hint",
                 "valid_axes", "protocol", "description"}
        unknown = set(d) - known
        if unknown:
            raise BenchmarkError(f"benchmark config has unknown keys {sorted(unknown)}; known keys: {sorted(known)}")
        for key in ("name", "env", "suites", "axes"):
            if key not in d:
                raise BenchmarkError(f"benchmark config lacks {key!r}")
        spec = BenchmarkSpec(
            name=str(d["name"]),
            env=dict(d["env"]),
            suites=[str(s) for s in d["suites"]],
            axes={str(k): list(v) if isinstance(v, (list, tuple)) else v for k, v in d["axes"].items()},
            episodes_per_cell=int(d.get("episodes_per_cell", 10)),
            seed=int(d.get("seed", 0)),
            axis_options={k: dict(v) for k, v in (d.get("axis_options") or {}).items()},
            requires=list(d.get("requires") or []),
            install_hint=str(d.get("install_hint") or ""),
            valid_axes=tuple(d["valid_axes"]) if d.get("valid_axes") else None,
        )
    if episodes is not None:
        if int(episodes) < 1:
            raise BenchmarkError(f"episodes must be >= 1, got {episodes}")
        spec.episodes_per_cell = int(episodes)
    return spec
