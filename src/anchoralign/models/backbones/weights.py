"""Checked weight I/O for backbones: clear errors for missing keys and shape mismatches."""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors.torch import load_file, save_file
from torch import nn


def _tied_aliases(module: nn.Module) -> set[str]:
    """State-dict keys that share storage with an earlier key (tied LM head / embeddings)."""
    seen: dict[int, str] = {}
    aliases = set()
    for k, v in module.state_dict(keep_vars=True).items():
        ptr = v.data_ptr()
        if ptr in seen and v.numel() > 0:
            aliases.add(k)
        else:
            seen[ptr] = k
    return aliases


def write_safetensors(module: nn.Module, path: str | Path) -> None:
    aliases = _tied_aliases(module)
    state = {k: v.detach().contiguous().cpu() for k, v in module.state_dict().items() if k not in aliases}
    save_file(state, str(path))


def read_safetensors(path: str | Path) -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"weights file {path} does not exist")
    return load_file(str(path))


def load_checked_state_dict(module: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Load `state` strictly; tied aliases may be absent. Errors list what is wrong and where."""
    expected = module.state_dict()
    aliases = _tied_aliases(module)
    mismatched = [
        f"{k}: weights {tuple(v.shape)} vs config {tuple(expected[k].shape)}"
        for k, v in state.items()
        if k in expected and tuple(v.shape) != tuple(expected[k].shape)
    ]
    if mismatched:
        raise ValueError(
            f"{len(mismatched)} weight shape(s) in {source} do not match the configuration (is config.json the one "
            "these weights were trained with?):\n  " + "\n  ".join(mismatched[:12])
        )
    missing = [k for k in expected if k not in state and k not in aliases]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        raise ValueError(
            f"{source} does not match the model: {len(missing)} missing key(s) {missing[:8]}, "
            f"{len(unexpected)} unexpected key(s) {unexpected[:8]}"
        )
    module.load_state_dict(state, strict=False)
