"""Prismatic checkpoints (the `prism-qwen25-extra-dinosiglip-224px-0_5b` layout) <-> PrismaticBackbone.

On-disk layout (docs/design.md §6.1):
    <run>/config.json                      Prismatic run config: {"model": {vision_backbone_id, llm_backbone_id,
                                           arch_specifier, image_resize_strategy, ...}} and/or the HF skeleton
                                           fields (text_config, timm_model_ids, image_sizes, ...)
    <run>/checkpoints/<name>.pt            torch.save({"model": {"projector": {...}, "llm_backbone": {...},
                                           ["vision_backbone": {...}]}})
    <run>/tokenizer/ (optional)            HF-format tokenizer (else pass `tokenizer_path`)

Keys are flattened as "<group>.<key>" and renamed as VLA-Adapter's finetune does:
`vision_backbone.dino_featurizer -> vision_backbone.featurizer`, `vision_backbone.siglip_featurizer ->
vision_backbone.fused_featurizer`, `llm_backbone.llm -> language_model`, `projector.projector.{0,2,4} ->
projector.fc{1,2,3}`, `gamma -> scale_factor`. Vision tower weights are read in transformers' layout (what
`save_prismatic_checkpoint` writes); released Prismatic runs usually hold no vision weights, and the towers
then come from HF-format folders (`vision_parts={"dino": dir, "siglip": dir}`). timm-layout tower weights
are refused with a message saying so (no timm -> transformers converter here).

An extra "anchoralign" entry in config.json carries an explicit PrismaticConfig (tiny/test sizes);
otherwise the ids select the known presets below.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch

from .prismatic import PrismaticBackbone, PrismaticConfig
from .tokenizer import load_tokenizer
from .weights import load_checked_state_dict

# Presets for the ids of the released checkpoint (docs/design.md §6.1).
VISION_PRESETS = {
    "dinosiglip-vit-so-224px": dict(
        dino=dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, intermediate_size=4096,
                  image_size=224, patch_size=14, num_register_tokens=4, layerscale_value=1.0, layer_norm_eps=1e-6),
        siglip=dict(hidden_size=1152, num_hidden_layers=27, num_attention_heads=16, intermediate_size=4304,
                    image_size=224, patch_size=14, layer_norm_eps=1e-6, hidden_act="gelu_pytorch_tanh"),
        image_size=224,
    ),
}
LLM_PRESETS = {
    "qwen25-0_5b-extra": dict(
        vocab_size=151936, hidden_size=896, intermediate_size=4864, num_hidden_layers=24, num_attention_heads=14,
        num_key_value_heads=2, max_position_embeddings=32768, rms_norm_eps=1e-6, tie_word_embeddings=True,
        rope_parameters={"rope_theta": 1000000.0, "rope_type": "default"}, hidden_act="silu",
    ),
}
TIMM_TO_PRESET = {
    ("vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"): "dinosiglip-vit-so-224px",
}

RENAMES = (
    ("vision_backbone.dino_featurizer.", "vision_backbone.featurizer."),
    ("vision_backbone.siglip_featurizer.", "vision_backbone.fused_featurizer."),
    ("llm_backbone.llm.", "language_model."),
    ("projector.projector.0.", "projector.fc1."),
    ("projector.projector.2.", "projector.fc2."),
    ("projector.projector.4.", "projector.fc3."),
)
# timm ViT keys sit directly under the tower: <tower>.blocks.N..., <tower>.patch_embed..., <tower>.pos_embed
_TIMM_MARKERS = re.compile(
    r"^vision_backbone\.(featurizer|fused_featurizer)\.(blocks\.\d+\.|patch_embed\.|pos_embed$|cls_token$|reg_token$)"
)


def _rename(key: str) -> str:
    for a, b in RENAMES:
        if key.startswith(a):
            key = b + key[len(a):]
            break
    return re.sub(r"(^|\.)gamma$", r"\1scale_factor", key)


def _unrename(key: str) -> str:
    for a, b in RENAMES:
        if key.startswith(b):
            return a + key[len(b):]
    raise KeyError(key)


def config_from_prismatic_json(cfg: dict) -> PrismaticConfig:
    """A PrismaticConfig from a Prismatic run config.json (explicit section, ids, or HF skeleton)."""
    if "anchoralign" in cfg:
        return PrismaticConfig.from_dict(cfg["anchoralign"])
    model = cfg.get("model", cfg)
    vid = model.get("vision_backbone_id") or TIMM_TO_PRESET.get(tuple(cfg.get("timm_model_ids", ())))
    lid = model.get("llm_backbone_id") or cfg.get("llm_backbone_id")
    if vid not in VISION_PRESETS:
        raise ValueError(f"unknown vision backbone {vid!r} in config.json; known: {sorted(VISION_PRESETS)}")
    arch = model.get("arch_specifier", cfg.get("arch_specifier", ""))
    if arch and not arch.endswith("fused-gelu-mlp"):
        raise ValueError(f"arch_specifier {arch!r} is not supported: only the fused-gelu-mlp projector is")
    if "text_config" in cfg:
        llm = {k: v for k, v in cfg["text_config"].items() if k not in ("architectures", "model_type", "transformers_version")}
    elif lid in LLM_PRESETS:
        llm = dict(LLM_PRESETS[lid])
    else:
        raise ValueError(f"unknown LLM backbone {lid!r} in config.json; known: {sorted(LLM_PRESETS)} (or give text_config)")
    v = VISION_PRESETS[vid]
    return PrismaticConfig(dino=dict(v["dino"]), siglip=dict(v["siglip"]), llm=llm, image_size=v["image_size"],
                           vision_feature_layer=-2, prompt_style="qwen", resize_mode="bicubic")


def find_checkpoint(run_dir: Path) -> Path:
    ckpts = sorted((run_dir / "checkpoints").glob("*.pt"))
    if not ckpts:
        raise FileNotFoundError(f"no checkpoints/*.pt in {run_dir} (a Prismatic run keeps its weights there)")
    latest = [c for c in ckpts if c.name.startswith("latest")]
    return latest[0] if latest else ckpts[-1]


def load_prismatic_checkpoint(
    path: str | Path,
    tokenizer_path: str | Path | None = None,
    vision_parts: dict[str, str | Path] | None = None,
    num_cameras: int = 2,
    dtype: torch.dtype | None = None,
) -> PrismaticBackbone:
    """Build the composite from a Prismatic run folder and load its weights (checked)."""
    run = Path(path)
    if not run.is_dir():
        raise FileNotFoundError(f"Prismatic checkpoint folder {run} does not exist (give a local path; no hub here)")
    if not (run / "config.json").exists():
        raise FileNotFoundError(f"{run} has no config.json (expected the Prismatic run config beside checkpoints/)")
    config = config_from_prismatic_json(json.loads((run / "config.json").read_text()))
    config.num_cameras = num_cameras
    tok_dir = Path(tokenizer_path) if tokenizer_path else run / "tokenizer"
    if not tok_dir.exists():
        raise FileNotFoundError(f"no tokenizer at {tok_dir}: pass tokenizer_path= an HF-format Qwen2.5 tokenizer folder")
    tokenizer = load_tokenizer(tok_dir)
    if config.prompt_style == "qwen" and "<|extra_0|>" not in tokenizer.get_vocab():
        tokenizer.add_tokens([f"<|extra_{i}|>" for i in range(256)], special_tokens=True)  # "extra" = 256 added
    ckpt = find_checkpoint(run)
    groups = torch.load(ckpt, map_location="cpu", weights_only=True)
    if "model" not in groups:
        raise ValueError(f"{ckpt} has no 'model' entry (keys {sorted(groups)[:6]}); not a Prismatic checkpoint")
    groups = groups["model"]
    for g in ("projector", "llm_backbone"):
        if g not in groups:
            raise ValueError(f"{ckpt} lacks the '{g}' weights (has {sorted(groups)})")
    state = {_rename(f"{g}.{k}"): v for g, sd in groups.items() for k, v in sd.items()}
    timm_keys = [k for k in state if k.startswith("vision_backbone.") and _TIMM_MARKERS.search(k)]
    if timm_keys:
        raise ValueError(
            f"{ckpt} holds vision weights in timm layout (e.g. {timm_keys[0]}); convert them to transformers' "
            "Dinov2/Siglip layout or drop them and pass vision_parts={'dino': DIR, 'siglip': DIR} (HF folders)"
        )
    model = PrismaticBackbone(config, tokenizer)
    if "vision_backbone" not in groups:
        if not vision_parts or set(vision_parts) != {"dino", "siglip"}:
            raise ValueError(
                f"{ckpt} has no vision_backbone weights; pass vision_parts={{'dino': DIR, 'siglip': DIR}} "
                "(HF-format DINOv2-with-registers and SigLIP folders)"
            )
        for name, attr in (("dino", "featurizer"), ("siglip", "fused_featurizer")):
            part = Path(vision_parts[name])
            if not part.is_dir():
                raise FileNotFoundError(f"vision part {name!r}: folder {part} does not exist")
            tower = getattr(model.vision_backbone, attr)
            src = type(tower).from_pretrained(str(part))
            state.update({f"vision_backbone.{attr}.{k}": v for k, v in src.state_dict().items()})
    load_checked_state_dict(model, state, source=str(ckpt))
    if dtype is not None:
        model = model.to(dtype)
    return model.eval()


def save_prismatic_checkpoint(model: PrismaticBackbone, path: str | Path, name: str = "latest-checkpoint.pt",
                              include_vision: bool = True) -> Path:
    """Write `model` in the Prismatic layout (the inverse of the load renames); used by tests and export."""
    from .lora import has_lora

    if has_lora(model):
        raise ValueError("merge the LoRA adapters (lora.merge_lora) before writing a Prismatic checkpoint")
    run = Path(path)
    (run / "checkpoints").mkdir(parents=True, exist_ok=True)
    groups: dict[str, dict[str, torch.Tensor]] = {"projector": {}, "llm_backbone": {}}
    if include_vision:
        groups["vision_backbone"] = {}
    for k, v in model.state_dict().items():
        if k.startswith("vision_backbone.") and not include_vision:
            continue
        orig = _unrename(k)
        group, _, rest = orig.partition(".")
        groups[group][rest] = v.detach().cpu().clone()
    torch.save({"model": groups}, run / "checkpoints" / name)
    cfg = {
        "model": {
            "vision_backbone_id": "custom",
            "llm_backbone_id": "custom",
            "arch_specifier": "no-align+fused-gelu-mlp",
            "image_resize_strategy": "resize-naive",
        },
        "anchoralign": model.config.to_dict(),
    }
    (run / "config.json").write_text(json.dumps(cfg, indent=2))
    model.tokenizer.save_pretrained(str(run / "tokenizer"))
    return run
