"""Build backbones from Hydra configs (`conf/backbone/*.yaml`, each `_target_` one function here).

Every builder returns a ready `VLMBackbone`: weights loaded, LM head frozen when asked, LoRA
injected when `lora.enabled` (then only the adapters train and `adapters_disabled()` is the anchor).
"""

from __future__ import annotations

from typing import Any, Mapping

import torch

from .base import VLMBackbone
from .lora import LoraSettings, apply_lora

_DTYPES = {"float32": torch.float32, "fp32": torch.float32, "bfloat16": torch.bfloat16, "bf16": torch.bfloat16,
           "float16": torch.float16, "fp16": torch.float16}


def _plain(x: Any) -> Any:
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf

        if isinstance(x, (DictConfig, ListConfig)):
            return OmegaConf.to_container(x, resolve=True)
    except ImportError:
        pass
    return x


def lora_settings(lora: Mapping | None) -> LoraSettings:
    lora = dict(_plain(lora) or {})
    unknown = set(lora) - set(LoraSettings.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown lora option(s) {sorted(unknown)}; known: {sorted(LoraSettings.__dataclass_fields__)}")
    return LoraSettings(**lora)


def finish(backbone: VLMBackbone, lora: Mapping | None, freeze_lm_head: bool = True) -> VLMBackbone:
    settings = lora_settings(lora)
    if settings.enabled:
        apply_lora(backbone, settings)
    if freeze_lm_head:
        backbone.freeze_lm_head()
    backbone.lora_settings = settings
    return backbone


def _dtype(name: str | None) -> torch.dtype | None:
    if name in (None, "auto"):
        return None
    if name not in _DTYPES:
        raise ValueError(f"unknown dtype {name!r}; use one of {sorted(_DTYPES)}")
    return _DTYPES[name]


def tiny_vlm(path: str | None = None, pretrained: bool = True, num_cameras: int = 2, freeze_lm_head: bool = True,
             lora: Mapping | None = None, seed: int = 0) -> VLMBackbone:
    from .tiny import build_tiny_vlm, load_tiny_vlm

    if pretrained:
        bb = load_tiny_vlm(path)
        if bb.num_cameras != num_cameras:
            raise ValueError(f"the pretrained tiny VLM was built for {bb.num_cameras} cameras, the config asks for {num_cameras}")
    else:
        bb = build_tiny_vlm(seed=seed, num_cameras=num_cameras)
    return finish(bb, lora, freeze_lm_head)


def prismatic_qwen25(path: str, tokenizer_path: str | None = None, vision_parts: Mapping | None = None,
                     num_cameras: int = 2, dtype: str | None = "bfloat16", freeze_lm_head: bool = True,
                     lora: Mapping | None = None) -> VLMBackbone:
    from .prismatic_checkpoint import load_prismatic_checkpoint

    from anchoralign.paths import resolve_path

    bb = load_prismatic_checkpoint(resolve_path(path), tokenizer_path=tokenizer_path,
                                   vision_parts=_plain(vision_parts), num_cameras=num_cameras, dtype=_dtype(dtype))
    return finish(bb, lora, freeze_lm_head)


def qwen25_vl(name_or_path: str, num_cameras: int = 2, dtype: str | None = "bfloat16", attn_implementation: str = "sdpa",
              image_pixels: int = 224 * 224, freeze_lm_head: bool = True, lora: Mapping | None = None) -> VLMBackbone:
    from .qwen_vl import QwenVLBackbone

    bb = QwenVLBackbone.from_pretrained(name_or_path, num_cameras=num_cameras, dtype=_dtype(dtype),
                                        attn_implementation=attn_implementation, image_pixels=image_pixels)
    return finish(bb, lora, freeze_lm_head)


def qwen25_vl_tiny(num_cameras: int = 2, seed: int = 0, freeze_lm_head: bool = True,
                   lora: Mapping | None = None) -> VLMBackbone:
    """Random tiny Qwen2.5-VL (tests and CPU smoke runs of the StarVLA path)."""
    from .qwen_vl import QwenVLBackbone

    return finish(QwenVLBackbone.tiny(seed=seed, num_cameras=num_cameras), lora, freeze_lm_head)
