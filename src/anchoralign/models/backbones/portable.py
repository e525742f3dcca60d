"""A backbone's architecture as data, so that a policy export rebuilds it without its pretrained weights.

`describe_backbone(bb)` -> `BackboneSpec` (family, the family's own config dict, cameras, LoRA
settings); `save_backbone_assets(bb, folder)` writes what is not a tensor (the tokenizer, and
Qwen2.5-VL's image processor); `build_backbone(spec, folder)` builds the same modules with
untrained weights from those two alone (no `backbone.path`, no hub), ready for the export's
safetensors. Only the families listed in `FAMILIES` are built: a spec read from a file names a
family, never a class or a function, so a crafted file cannot make the loader import anything.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .base import VLMBackbone

FAMILIES = ("prismatic", "qwen25_vl")
TOKENIZER_DIR = "tokenizer"
IMAGE_PROCESSOR_DIR = "image_processor"


@dataclass
class BackboneSpec:
    family: str  # one of FAMILIES
    config: dict[str, Any]  # PrismaticConfig.to_dict() or Qwen2_5_VLConfig.to_dict()
    num_cameras: int
    lora: dict[str, Any] | None = None  # LoraSettings fields when adapters are injected
    freeze_lm_head: bool = True
    options: dict[str, Any] = field(default_factory=dict)  # family-specific constructor arguments

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"backbone family {self.family!r} is not one this package can rebuild; known: {list(FAMILIES)}")
        if not isinstance(self.config, dict):
            raise ValueError(f"backbone config must be a mapping, got {type(self.config).__name__}")
        self.num_cameras = int(self.num_cameras)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "BackboneSpec":
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown backbone spec fields {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)


def _family(bb: VLMBackbone) -> str:
    from .prismatic import PrismaticBackbone
    from .qwen_vl import QwenVLBackbone

    if isinstance(bb, PrismaticBackbone):
        return "prismatic"
    if isinstance(bb, QwenVLBackbone):
        return "qwen25_vl"
    raise ValueError(f"cannot describe a {type(bb).__name__} backbone for a portable export: only "
                     f"{list(FAMILIES)} backbones (PrismaticBackbone, QwenVLBackbone) can be rebuilt without their code path")


def describe_backbone(bb: VLMBackbone) -> BackboneSpec:
    family = _family(bb)
    settings = getattr(bb, "lora_settings", None)
    from .lora import has_lora

    lora = None
    if has_lora(bb):
        if settings is None or not settings.enabled:
            raise ValueError("the backbone carries LoRA adapters but no lora_settings (build it through "
                             "models.backbones.factory, which records them)")
        lora = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(settings).items()}
    frozen = not any(p.requires_grad for p in bb.lm_head.parameters())
    if family == "prismatic":
        cfg = {k: v for k, v in bb.config.to_dict().items() if k != "family"}
        return BackboneSpec("prismatic", cfg, bb.num_cameras, lora, frozen)
    # to_json_string round-trips through JSON, so what is written is exactly what is read back.
    cfg = json.loads(bb.model.config.to_json_string(use_diff=False))
    return BackboneSpec("qwen25_vl", cfg, bb.num_cameras, lora, frozen,
                        options={"instruction_template": bb.instruction_template})


def save_backbone_assets(bb: VLMBackbone, folder: str | Path) -> Path:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    bb.tokenizer.save_pretrained(str(folder / TOKENIZER_DIR))
    if _family(bb) == "qwen25_vl":
        bb.image_processor.save_pretrained(str(folder / IMAGE_PROCESSOR_DIR))
    return folder


def build_backbone(spec: BackboneSpec, folder: str | Path) -> VLMBackbone:
    """The spec's modules with fresh weights (to be overwritten), LoRA injected as recorded."""
    from .factory import finish
    from .tokenizer import load_tokenizer

    folder = Path(folder)
    tok_dir = folder / TOKENIZER_DIR
    if not tok_dir.is_dir():
        raise FileNotFoundError(f"{tok_dir} is missing: a portable export keeps the backbone's tokenizer there")
    if spec.family == "prismatic":
        from .prismatic import PrismaticBackbone, PrismaticConfig

        cfg = PrismaticConfig.from_dict(dict(spec.config))
        if cfg.num_cameras != spec.num_cameras:
            raise ValueError(f"backbone spec: config has {cfg.num_cameras} cameras, spec {spec.num_cameras}")
        bb: VLMBackbone = PrismaticBackbone(cfg, load_tokenizer(tok_dir))
    else:
        from transformers import AutoTokenizer, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        from .qwen_vl import QwenVLBackbone

        ip_dir = folder / IMAGE_PROCESSOR_DIR
        if not ip_dir.is_dir():
            raise FileNotFoundError(f"{ip_dir} is missing: a Qwen2.5-VL export keeps its image processor there")
        model = Qwen2_5_VLForConditionalGeneration(Qwen2_5_VLConfig.from_dict(dict(spec.config)))
        bb = QwenVLBackbone(model, AutoTokenizer.from_pretrained(str(tok_dir)),
                            Qwen2VLImageProcessorPil.from_pretrained(str(ip_dir)), num_cameras=spec.num_cameras,
                            **dict(spec.options))
    return finish(bb, spec.lora, spec.freeze_lm_head)
