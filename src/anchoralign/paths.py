"""Where a run writes, where relative paths point, and where the package's own files are.

The one home for these rules (docs/design.md, "Floors"): it sits below every floor and imports
nothing of the package, so sim, data, models and every entry point can share it without an
import pointing upward.

A run directory is chosen in one order everywhere: an explicit `out_dir` key (scripts, tests),
then the config's `paths.output_dir` (the `paths` group; `${hydra:runtime.output_dir}` by
default), then the running Hydra job's output directory, then the caller's fallback.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any


def hydra_output_dir() -> Path | None:
    """The running Hydra job's output directory, or None outside a Hydra app (tests, notebooks)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except Exception:  # noqa: BLE001 - ValueError when no Hydra app runs; ImportError without Hydra
        return None


def _cfg_key(cfg: Any, dotted: str) -> Any:
    """`cfg[dotted]` or None: a missing key, or `${hydra:...}` read outside a Hydra app, is None."""
    node = cfg
    try:
        for part in dotted.split("."):
            node = node.get(part) if hasattr(node, "get") else getattr(node, part, None)
            if node is None:
                return None
    except Exception:  # noqa: BLE001 - an interpolation that cannot resolve here
        return None
    return node


def run_dir(cfg: Any, fallback: str | Path | None = None, *, prefer_hydra: bool = False) -> Path:
    """The run directory of `cfg` (order in the module docstring); ValueError when none is found.

    `prefer_hydra=True` puts the running job's directory before the config keys: `eval.py` and
    `analyze.py` write into their own job directory even when the config carries another `out_dir`.
    """
    candidates = [lambda: _cfg_key(cfg, "out_dir"), lambda: _cfg_key(cfg, "paths.output_dir")]
    candidates.insert(0 if prefer_hydra else 2, hydra_output_dir)
    for get in candidates:
        out = get()
        if out not in (None, ""):
            return Path(str(out))
    if fallback is None:
        raise ValueError("no run directory: set out_dir= or paths.output_dir=, or run inside a Hydra app")
    return Path(str(fallback))


def resolve_path(p: str | Path) -> Path:
    """Relative paths are relative to where the command was started (Hydra may change the cwd)."""
    p = Path(str(p))
    if p.is_absolute():
        return p
    try:
        from hydra.utils import get_original_cwd

        return Path(get_original_cwd()) / p
    except (ImportError, ValueError):
        return Path.cwd() / p


def default_data_dir() -> Path:
    """`./data`, the same place as the config tree's `paths.data_dir` (`${hydra:runtime.cwd}/data`)."""
    return Path.cwd() / "data"


def conf_dir() -> Path:
    """The config tree shipped inside the package (`anchoralign/conf`, the repository's `conf/`).

    In a checkout `src/anchoralign/conf` is a symbolic link to `conf/`, so Hydra's entry points
    and package code read one tree; a wheel copies the tree in as package data, so a
    non-editable install finds it without the repository.
    """
    return Path(str(resources.files("anchoralign") / "conf"))
