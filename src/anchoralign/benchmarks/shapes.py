"""Random-weight backbones of a real model's shape, for cost benchmarks (`conf/backbone/qwen25_0_5b_shape.yaml`).

`qwen25_0_5b_shape`: VLA-Adapter's Prismatic composite with the real Qwen2.5-0.5B decoder
(hidden 896, 24 layers, 14 heads, 2 KV heads, intermediate 4864, vocab 151936, tied
embeddings; docs/design.md §6.1) and the real patch grid (patch 14, 4 DINOv2
registers, second-to-last block), but small vision towers so that a training step fits a CPU.
`num_layers` (default 24) may cut the decoder depth for a CPU run: every per-layer proportion
(widths, heads, LoRA rank, one head block per layer) stays, and the anchor's floor moves by
<0.5% (both the teacher pass and the training step scale with depth).
The real towers (DINOv2 ViT-L + SigLIP SO400M) would add ~0.7 TFLOP per sample of frozen
forward; `flops.py` can count their cost analytically (`real_towers()`), only the timing uses
the small ones. The tokenizer is the tiny word-level one with the real Qwen chat prompt (system
turn included), so the text positions are about as many as VLA-Adapter's.
"""

from __future__ import annotations

from typing import Mapping

from anchoralign.models.backbones.base import VLMBackbone

QWEN25_0_5B = dict(
    vocab_size=151936, hidden_size=896, intermediate_size=4864, num_hidden_layers=24, num_attention_heads=14,
    num_key_value_heads=2, max_position_embeddings=32768, rms_norm_eps=1e-6, tie_word_embeddings=True,
    rope_parameters={"rope_theta": 1000000.0, "rope_type": "default"},
)
# VLA-Adapter's towers (docs/design.md §6.1): for the analytic count only.
DINOV2_L_REG4 = dict(hidden_size=1024, num_hidden_layers=24, num_attention_heads=16, mlp_ratio=4, patch_size=14,
                     num_register_tokens=4)
SIGLIP_SO400M = dict(hidden_size=1152, intermediate_size=4304, num_hidden_layers=27, num_attention_heads=16,
                     patch_size=14)


def prismatic_config(image_size: int = 224, num_cameras: int = 2, tower_width: int = 64, tower_layers: int = 2,
                     real_towers: bool = False, vocab_size: int | None = None, num_layers: int = 24):
    from anchoralign.models.backbones.prismatic import PrismaticConfig

    if image_size % 14:
        raise ValueError(f"image_size must be a multiple of the patch size 14, got {image_size}")
    if real_towers:
        dino = dict(DINOV2_L_REG4, image_size=image_size, layerscale_value=1.0)
        siglip = dict(SIGLIP_SO400M, image_size=image_size, hidden_act="gelu_pytorch_tanh")
    else:
        tower = dict(hidden_size=tower_width, num_hidden_layers=tower_layers, num_attention_heads=max(1, tower_width // 32),
                     image_size=image_size, patch_size=14, layer_norm_eps=1e-6)
        dino = dict(tower, num_register_tokens=4, layerscale_value=1.0, mlp_ratio=4)
        siglip = dict(tower, intermediate_size=4 * tower_width, hidden_act="gelu_pytorch_tanh")
    if num_layers < 1:
        raise ValueError(f"num_layers must be >= 1, got {num_layers}")
    llm = dict(QWEN25_0_5B, pad_token_id=0, eos_token_id=0, num_hidden_layers=num_layers)
    if vocab_size is not None:
        llm["vocab_size"] = vocab_size
    return PrismaticConfig(
        dino=dino, siglip=siglip, llm=llm, num_cameras=num_cameras, image_size=image_size,
        vision_feature_layer=-2, prompt_style="qwen", resize_mode="bicubic",
        camera_names=["front", "wrist"][:num_cameras] if num_cameras <= 2 else [f"cam{i}" for i in range(num_cameras)],
    )


def qwen25_0_5b_shape(image_size: int = 224, num_cameras: int = 2, tower_width: int = 64, tower_layers: int = 2,
                      num_layers: int = 24, freeze_lm_head: bool = True, lora: Mapping | None = None,
                      seed: int = 0) -> VLMBackbone:
    import torch

    from anchoralign.models.backbones.factory import finish
    from anchoralign.models.backbones.prismatic import PrismaticBackbone
    from anchoralign.models.backbones.tokenizer import build_tiny_tokenizer

    torch.manual_seed(seed)
    bb = PrismaticBackbone(prismatic_config(image_size, num_cameras, tower_width, tower_layers, num_layers=num_layers),
                           build_tiny_tokenizer())
    return finish(bb, lora, freeze_lm_head)
