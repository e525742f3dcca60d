"""VLM backbones: one interface (base.py), the Prismatic-style composite, native Qwen2.5-VL, the tiny VLM.

Heavy modules load lazily: `from anchoralign.models.backbones import load_tiny_vlm` imports only what it needs.
"""

from .base import BackboneOutput, VLMBackbone

_LAZY = {
    "PrismaticBackbone": ".prismatic", "PrismaticConfig": ".prismatic",
    "QwenVLBackbone": ".qwen_vl",
    "load_tiny_vlm": ".tiny", "build_tiny_vlm": ".tiny", "tiny_config": ".tiny",
    "LoraSettings": ".lora", "apply_lora": ".lora", "merge_lora": ".lora",
    "load_prismatic_checkpoint": ".prismatic_checkpoint", "save_prismatic_checkpoint": ".prismatic_checkpoint",
    "build_tiny_tokenizer": ".tokenizer",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(name)


__all__ = ["BackboneOutput", "VLMBackbone", *_LAZY]
