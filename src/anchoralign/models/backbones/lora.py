"""LoRA on a backbone through peft, injected in place (docs/design.md §6.6).

Adapters go on every `nn.Linear` of the backbone (peft's "all-linear": vision towers, projector and
LM; `scope: all`) or of its decoder only (`scope: decoder`: towers and projector stay the pretrained
ones), except the LM head, which stays frozen for alignment. They are injected into the backbone
module itself rather than wrapping it in a PeftModel, so the backbone keeps its interface
(`forward(images, instructions, ...)`) and `adapters_disabled()` turns the same weights into the
pretrained network: the anchor teacher without a second copy.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator, Sequence

from peft import LoraConfig, inject_adapter_in_model
from peft.tuners.tuners_utils import BaseTunerLayer
from torch import nn


LORA_SCOPES = ("all", "decoder")


@dataclass
class LoraSettings:
    enabled: bool = False
    r: int = 64  # paper: r=64, alpha=128 (scale 2)
    alpha: int = 128
    dropout: float = 0.0
    init: str | bool = "gaussian"  # VLA-Adapter's init_lora_weights; B starts at zero either way
    exclude: Sequence[str] = ("lm_head",)  # module-name suffixes never adapted
    # all: towers, projector and decoder; decoder: the decoder only (the backbone's `decoder` module).
    # With frozen towers the anchor's teacher sees exactly the student's vision tokens, and on a CPU the
    # towers then run once per step instead of forward + backward + a teacher pass.
    scope: str = "all"

    def __post_init__(self):
        if self.scope not in LORA_SCOPES:
            raise ValueError(f"lora.scope must be one of {LORA_SCOPES}, got {self.scope!r}")


def lora_target_names(module: nn.Module, exclude: Sequence[str] = ("lm_head",)) -> list[str]:
    """Full names of every nn.Linear in `module` except those whose name ends with an excluded suffix."""
    names = []
    for name, sub in module.named_modules():
        if isinstance(sub, nn.Linear) and not any(name == e or name.endswith("." + e) for e in exclude):
            names.append(name)
    return names


def has_lora(module: nn.Module) -> bool:
    return any(isinstance(m, BaseTunerLayer) for m in module.modules())


def apply_lora(module: nn.Module, settings: LoraSettings) -> nn.Module:
    """Inject LoRA adapters in place; afterwards only the adapter weights require grad."""
    if settings.r <= 0:
        raise ValueError(f"LoRA rank must be positive, got r={settings.r}")
    if has_lora(module):
        raise ValueError("this module already has LoRA adapters; merge_lora() it before applying new ones")
    targets = lora_target_names(module, settings.exclude)
    if settings.scope == "decoder":
        decoder = getattr(module, "decoder", None)
        if not isinstance(decoder, nn.Module):
            raise ValueError(f"lora.scope=decoder but {type(module).__name__} exposes no `decoder` module; use lora.scope=all")
        inside = {id(m) for m in decoder.modules()}
        targets = [n for n in targets if id(module.get_submodule(n)) in inside]
    if not targets:
        raise ValueError(f"no nn.Linear layers to adapt in this module (lora.scope={settings.scope})")
    cfg = LoraConfig(
        r=settings.r,
        lora_alpha=settings.alpha,
        lora_dropout=settings.dropout,
        target_modules=targets,
        init_lora_weights=settings.init,
        bias="none",
    )
    inject_adapter_in_model(cfg, module)
    for name, p in module.named_parameters():
        p.requires_grad_("lora_" in name)
    return module


@contextlib.contextmanager
def adapters_disabled(module: nn.Module) -> Iterator[None]:
    """Turn every LoRA layer off within the context (restoring each layer's previous state)."""
    layers = [m for m in module.modules() if isinstance(m, BaseTunerLayer)]
    before = [not m.disable_adapters for m in layers]
    # peft's enable_adapters() also flips requires_grad of the adapter weights; remember and
    # restore it so entering the context does not change what trains.
    grads = [(p, p.requires_grad) for m in layers for n, p in m.named_parameters() if "lora_" in n]
    for m in layers:
        if m.merged:
            raise RuntimeError("adapters are merged into the weights; the pretrained network is no longer available")
        m.enable_adapters(False)
    try:
        yield
    finally:
        for m, on in zip(layers, before):
            m.enable_adapters(on)
        for p, g in grads:
            p.requires_grad_(g)


def merge_lora(module: nn.Module) -> nn.Module:
    """Fold the adapters into the base weights and remove the LoRA layers (export path)."""
    replaced = []
    for name, sub in list(module.named_modules()):
        if isinstance(sub, BaseTunerLayer):
            replaced.append((name, sub))
    for name, sub in replaced:
        sub.merge()
        parent_name, _, child = name.rpartition(".")
        parent = module.get_submodule(parent_name) if parent_name else module
        setattr(parent, child, sub.get_base_layer())
    return module


def lora_state_dict(module: nn.Module) -> dict:
    """Only the adapter weights (what a LoRA checkpoint needs beside the pretrained backbone)."""
    return {k: v for k, v in module.state_dict().items() if "lora_" in k}
