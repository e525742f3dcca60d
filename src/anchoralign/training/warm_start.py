"""The warm-start store: finished head warm-ups kept on disk under what determines them.

Why: on a CPU the head warm-up (training/head_warmup.py: the locator's rendered scenes, the demo-frame
cache, the head's cached steps) is most of a default run: 3,065 of 4,376 s on the 2-core machine
(docs/design.md §6.8). Several runs repeat it exactly: every arm of a grid seed whose policy starts
from the same weights (the LoRA arms differ only in finetuning's losses, which start after the
warm-up), a run re-evaluated with other settings, a run re-trained after a finetuning change. A hit
loads the warmed modules and the locator's per-episode answers instead of recomputing them.

A hit must be the computation this run would have done, so the key (`warm_start_key`) hashes
everything the warm-up reads:

- the policy's state when the warm-up starts: the backbone, the action queries, the initial weights of
  every module the warm-up trains, the proprio bounds buffer;
- the `backbone`, `action_head` and `policy` config subtrees (flags that change the forward pass
  without changing a weight) and the warm-up's own config;
- LoRA only where it acts. Adapters whose B matrices are all zero (as peft makes them) add exactly zero
  to every layer, and the warm-up reads the backbone frozen: the backbone is then hashed as the model
  without adapters (their tensors left out, peft's `.base_layer` names mapped back), and `backbone.lora`
  and `policy.finetune`, which only decide what trains after the warm-up, are left out of the config.
  So the frozen arm, the LoRA arms and the full-finetuning arm of a seed share one warm-up (their heads
  are drawn alike: models/policy.build_policy), and so do grid seeds that differ only in LoRA's A
  (`warmup_seed` fixed: conf/train.yaml);
- not Knowledge Insulation's two policy flags (`AFTER_WARMUP_POLICY_KEYS`): its stop-gradient changes no
  value of the forward pass and the warm-up trains no backbone weight it could stop, and its FAST rows
  are only read when FAST tokens are fed, which the warm-up never does. So the co-training + KI arm shares
  its seed's warm-up (it made its own before: 2,602 s that came out identical to the shared one, the
  same held-out locator error and warm-up val L_action, on the paper grid of docs/results/);
- the data: the train and val episodes (their instructions, actions and states), the normalisation,
  the files under the dataset root (relative path and size; images are not read; not the collection's
  `collect_summary.json`, which records where and how fast it ran), the rollout view's
  crop, image size, cameras and the world the locator's scenes come from;
- the package's source up to the training floor (sim, data, models, objectives, training: every .py
  file there), so that a code change there never reuses a warm-up made by older code; the floors
  above (evaluation, analysis, serving, benchmarks) cannot change a warm-up and are left out.

The warm-up is deterministic given these (its generators are seeded from its config), so a miss and
a hit give the same weights. Entries are safetensors + JSON: loading one runs no code
(a file from elsewhere is only ever read as tensors and numbers). The frozen arm (no LoRA in its backbone)
and an arm with other policy flags get their own entries.

Layout: `<store>/<key>/state.safetensors` (the warmed modules' tensors under their policy names, and
`episode_grounding` when the locator reads per episode) and `<store>/<key>/entry.json` (format,
the warm-up's logged result, what the key covered, when and where it was made). An entry is written to
a temporary folder and renamed, so a crash never leaves half an entry; delete a folder to drop it.
Concurrent runs of the same key (a SLURM array) each compute it and the last rename wins: same bytes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from anchoralign.data.collect import SUMMARY_FILE as COLLECT_SUMMARY_FILE

log = logging.getLogger(__name__)

FORMAT = "anchoralign.warm_start/1"
STATE_FILE = "state.safetensors"
ENTRY_FILE = "entry.json"
EPISODE_GROUNDING = "episode_grounding"  # the tensor name of the locator's per-episode answers
CONFIG_KEYS = ("backbone", "action_head", "policy")  # run-config subtrees in the key
# policy flags that only act after the warm-up, whatever LoRA does (module doc): left out of the key
AFTER_WARMUP_POLICY_KEYS = ("insulate_action_head", "action_tokens")


def warmed_modules(policy) -> dict[str, nn.Module]:
    """The policy's modules the warm-up trains, by their attribute names (head_warmup.fit_head / fit_locator)."""
    names = ("action_head", "proprio_projector", "locator_projector", "locator", "offset_locator")
    return {n: m for n in names if isinstance(m := getattr(policy, n, None), nn.Module)}


def _update_tensor(h, name: str, t: torch.Tensor) -> None:
    t = t.detach().cpu().contiguous()
    h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
    h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")


# The floors above training (docs/design.md §1) cannot change a warm-up: editing them keeps the store's entries.
ABOVE_TRAINING = ("evaluation", "analysis", "serving", "benchmarks", "testing")


def package_digest() -> str:
    """sha256 over the .py files (relative path + bytes) of the package's floors up to training."""
    root = Path(str(resources.files("anchoralign")))  # the installed package (a wheel's too), not the repository
    h = hashlib.sha256()
    for p in sorted(root.rglob("*.py")):
        if p.relative_to(root).parts[0] in ABOVE_TRAINING:
            continue
        h.update(p.relative_to(root).as_posix().encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


def lora_is_inert(policy) -> bool:
    """True when every LoRA B matrix of the backbone is zero (or there is no LoRA): the adapters add nothing."""
    bs = [t for n, t in policy.backbone.state_dict().items() if "lora_B" in n]
    return all(not bool(t.any()) for t in bs)


def policy_digest(policy) -> str:
    """sha256 over the tensors the warm-up reads or trains (module doc), by name. The backbone's bytes are
    hashed whole (key and load took 0.1 s with the tiny VLM here); sha256 runs at roughly 0.5-1 GB/s a core, so a few
    seconds for Qwen2.5-0.5B, against a warm-up of many minutes. Inert LoRA is hashed as no LoRA (module doc)."""
    h = hashlib.sha256()
    read = ("backbone.", "action_queries", "proprio_xy_bounds", *(f"{n}." for n in warmed_modules(policy)))
    inert = lora_is_inert(policy)
    items = []
    for name, t in policy.state_dict().items():
        if not (name.startswith(read) or name in read):
            continue
        if inert and name.startswith("backbone."):
            if ".lora_" in name:
                continue
            name = name.replace(".base_layer.", ".")
        items.append((name, t))
    for name, t in sorted(items, key=lambda x: x[0]):
        _update_tensor(h, name, t)
    return h.hexdigest()


def data_digest(datamodule) -> str:
    """sha256 over what the warm-up reads of the data (module doc)."""
    h = hashlib.sha256()
    source = datamodule.source
    for split in ("train_set", "val_set"):
        ds = getattr(datamodule, split, None)
        episodes = [] if ds is None else [int(e) for e in ds.episodes]
        h.update(f"{split}:{episodes}".encode())
        for e in episodes:
            h.update(source.instruction(e).encode() + b"\0")
            h.update(np.ascontiguousarray(source.actions(e), dtype=np.float32).tobytes())
            h.update(np.ascontiguousarray(source.states(e), dtype=np.float32).tobytes())
    stats = {k: v for k, v in datamodule.norm_stats.to_dict().items() if k != "source"}  # source: a path
    aug = getattr(datamodule, "augment", None)
    sample = datamodule.train_set[0]
    h.update(json.dumps({"norm_stats": stats, "crop_area": getattr(aug, "crop_area", None),
                         "image_size": int(sample.images.shape[-1]), "cameras": list(source.camera_names),
                         "world": getattr(datamodule, "benchmark", None)}, sort_keys=True).encode())
    root = Path(source.source_path)
    if root.is_dir():
        for p in sorted(root.rglob("*")):
            # the collection's summary says how the collection ran (its output path, wall time, speed), not what
            # it wrote: hashed, the same demos collected in another clone or on a busier machine missed the store
            if p.is_file() and p.relative_to(root).as_posix() != COLLECT_SUMMARY_FILE:
                h.update(f"{p.relative_to(root).as_posix()}|{p.stat().st_size}\n".encode())
    return h.hexdigest()


def warm_start_key(policy, datamodule, warmup_config: Mapping[str, Any], run_config: Mapping[str, Any] | None) -> dict[str, str]:
    """The key's parts (hex digests) and `key`, their joint digest (module doc)."""
    subtrees = {k: (run_config or {}).get(k) for k in CONFIG_KEYS}
    if isinstance(subtrees["policy"], Mapping):
        subtrees["policy"] = {k: v for k, v in subtrees["policy"].items() if k not in AFTER_WARMUP_POLICY_KEYS}
    if lora_is_inert(policy):  # what trains after the warm-up does not change it (module doc)
        drop = {"backbone": "lora", "policy": "finetune"}
        subtrees = {k: ({kk: vv for kk, vv in v.items() if kk != drop.get(k)} if isinstance(v, Mapping) else v)
                    for k, v in subtrees.items()}
    parts = {
        "format": FORMAT,
        "package": package_digest(),
        "policy_state": policy_digest(policy),
        "data": data_digest(datamodule),
        "config": hashlib.sha256(json.dumps({"warmup": dict(warmup_config), **subtrees}, sort_keys=True,
                                            default=str).encode()).hexdigest(),
    }
    parts["key"] = hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:24]
    return parts


@dataclass
class WarmStart:
    """A loaded entry: where it came from and the warm-up result it logged when it was made."""

    path: Path
    result: dict[str, Any]
    episode_grounding: torch.Tensor | None


class WarmStartStore:
    """A folder of warm-up entries (module doc)."""

    def __init__(self, root: str | Path):
        self.root = Path(root).expanduser()

    def entry_dir(self, key: str) -> Path:
        return self.root / key

    def load(self, key: str, policy) -> WarmStart | None:
        """Fill the policy's warmed modules from entry `key`; None when there is none. An entry that does not
        fit this policy (which its key rules out unless the folder was edited) is reported and ignored."""
        d = self.entry_dir(key)
        if not (d / STATE_FILE).is_file() or not (d / ENTRY_FILE).is_file():
            return None
        try:
            meta = json.loads((d / ENTRY_FILE).read_text())
            if meta.get("format") != FORMAT:
                raise ValueError(f"format {meta.get('format')!r}, expected {FORMAT!r}")
            tensors = load_file(str(d / STATE_FILE))
            grounding = tensors.pop(EPISODE_GROUNDING, None)
            modules = warmed_modules(policy)
            for name, module in modules.items():
                prefix = f"{name}."
                module.load_state_dict({k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)})
            stray = [k for k in tensors if not k.startswith(tuple(f"{n}." for n in modules))]
            if stray:
                raise ValueError(f"tensors of no warmed module: {stray[:3]}")
        except Exception as e:  # a damaged or hand-edited entry: recompute rather than train on it
            log.warning("warm-start store: %s cannot be used (%s); the warm-up runs again and replaces it. "
                        "Delete the folder if this repeats.", d, e)
            return None
        return WarmStart(d, dict(meta.get("result") or {}), grounding)

    def hold_or_wait(self, key: str, policy, poll_s: float = 15.0) -> WarmStart | None:
        """After a miss: take the hold on computing `key` and return None (compute it now, then `release`),
        or, while a live process on this machine holds it (another copy of a grid command), wait for its
        entry and return that (anchoralign/holds.py)."""
        from anchoralign import holds

        hit: WarmStart | None = None

        def made() -> bool:
            nonlocal hit
            hit = self.load(key, policy)
            return hit is not None

        if holds.hold_unless(self.root / f".{key}.computing", made, f"computing warm-start entry {key}", poll_s):
            return None
        return hit

    def release(self, key: str) -> None:
        """Drop this process's hold on computing `key` (hold_or_wait)."""
        from anchoralign import holds

        holds.release(self.root / f".{key}.computing")

    def save(self, key_parts: Mapping[str, str], policy, result: Mapping[str, Any],
             episode_grounding: torch.Tensor | None) -> Path:
        """Write the policy's warmed modules (and the per-episode answers) as entry `key_parts["key"]`."""
        key = key_parts["key"]
        tensors = {f"{n}.{k}": v.detach().cpu().contiguous().clone()
                   for n, m in warmed_modules(policy).items() for k, v in m.state_dict().items()}
        if episode_grounding is not None:
            tensors[EPISODE_GROUNDING] = episode_grounding.detach().float().cpu().contiguous()
        final = self.entry_dir(key)
        tmp = self.root / f".{key}.{os.getpid()}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        save_file(tensors, str(tmp / STATE_FILE))
        meta = {"format": FORMAT, "key": dict(key_parts), "result": dict(result),
                "made": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host": os.uname().nodename}
        (tmp / ENTRY_FILE).write_text(json.dumps(meta, indent=2, default=str))
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        return final
