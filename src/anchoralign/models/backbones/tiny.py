"""The tiny VLM: the Prismatic-style composite at a CPU size, and the shipped pretrained weights.

Sizes: 64x64 images, patch 8 -> 64 patches per image per tower; two 2-layer towers of width 64;
fused 128-d patches; a 4-layer Qwen2 LM of width 128 with GQA (4 query heads, 2 KV heads).
Both towers use their last block (`vision_feature_layer=-1`): with 2 layers, Prismatic's
"second-to-last block" would leave half of each tower unused.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from ..seeding import own_seed
from .prismatic import PrismaticBackbone, PrismaticConfig
from .tokenizer import build_tiny_tokenizer

ASSET_DIR_NAME = "tiny_vlm"


def tiny_config(vocab_size: int, num_cameras: int = 2, image_size: int = 64, patch_size: int = 8,
                projector_merge: int = 1, conv_stem: list[int] | None = None, coord_channels: bool = False) -> PrismaticConfig:
    """`patch_size` is in image pixels; with a conv stem of stride s the towers patchify its map with
    patch_size / s (patch 8 and a two-stage stem: 2 x 2 patches of the 16 x 16 map)."""
    stride = 2 ** len(conv_stem or ())
    if patch_size % stride:
        raise ValueError(f"patch_size={patch_size} is not a multiple of the conv stem's stride {stride}")
    tower = dict(
        hidden_size=64, intermediate_size=128, num_hidden_layers=2, num_attention_heads=2,
        image_size=image_size // stride, patch_size=patch_size // stride, layer_norm_eps=1e-6,
        **({"num_channels": int(conv_stem[-1])} if conv_stem else {}),
    )
    llm = dict(
        vocab_size=vocab_size, hidden_size=128, intermediate_size=384, num_hidden_layers=4,
        num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=1024, rms_norm_eps=1e-6,
        tie_word_embeddings=True, rope_parameters={"rope_theta": 10000.0, "rope_type": "default"},
        pad_token_id=0, eos_token_id=0,
        # Qwen2's 0.02 is sized for d >= 896; at d = 128 it leaves attention uniform and slow to learn
        # (measured: word questions 94% after 100 pretraining steps with 1/sqrt(d), 12% with 0.02).
        initializer_range=128 ** -0.5,
    )
    return PrismaticConfig(
        dino={**tower, "num_register_tokens": 0, "layerscale_value": 1.0},
        siglip=dict(tower, hidden_act="gelu_pytorch_tanh"),
        llm=llm,
        num_cameras=num_cameras,
        image_size=image_size,
        vision_feature_layer=-1,
        vision_feature_norm=True,
        prompt_style="plain",
        resize_mode="bilinear",
        camera_names=["front", "wrist"][:num_cameras] if num_cameras <= 2 else [f"cam{i}" for i in range(num_cameras)],
        projector_merge=projector_merge,
        conv_stem=list(conv_stem) if conv_stem else None,
        coord_channels=coord_channels,
    )


def build_tiny_vlm(seed: int = 0, num_cameras: int = 2, tokenizer=None, patch_size: int = 8,
                   projector_merge: int = 1, conv_stem: list[int] | None = None,
                   coord_channels: bool = False, image_size: int = 64) -> PrismaticBackbone:
    """A randomly initialised tiny VLM (what pretraining starts from and tests build). patch_size=4
    with projector_merge=2 keeps the 64 LM tokens per image of the default and gives the towers
    4x finer patches (benchmarks/tower_shapes.py)."""
    tokenizer = tokenizer or build_tiny_tokenizer()
    cfg = tiny_config(len(tokenizer), num_cameras=num_cameras, image_size=image_size, patch_size=patch_size,
                      projector_merge=projector_merge, conv_stem=conv_stem, coord_channels=coord_channels)
    # its own seed, without resetting the run's generator (what draws after it, LoRA's A included, follows the run's seed)
    with own_seed(seed):
        return PrismaticBackbone(cfg, tokenizer)


def tiny_vlm_asset_dir() -> Path:
    return Path(str(resources.files("anchoralign") / "assets" / ASSET_DIR_NAME))


def load_tiny_vlm(path: str | Path | None = None) -> PrismaticBackbone:
    """The shipped pretrained tiny VLM (or a folder written by pretraining / save_pretrained)."""
    path = Path(path) if path is not None else tiny_vlm_asset_dir()
    if not (path / "model.safetensors").exists():
        raise FileNotFoundError(
            f"no pretrained tiny VLM at {path}; run `python train.py +experiment=pretrain_vlm` and copy its "
            "backbone folder there (or pass the folder it wrote)"
        )
    return PrismaticBackbone.from_pretrained(path)
