# VLA-Adapter's backbone: Prismatic "prism-qwen25-extra-dinosiglip-224px-0_5b" (DINOv2 + SigLIP, Qwen2.5-0.5B).
# Needs the weights locally (no hub download here): the Prismatic run folder (config.json + checkpoints/*.pt),
# an HF-format Qwen2.5 tokenizer, and, when the .pt holds no vision weights, HF-format towers.
_target_: anchoralign.models.backbones.factory.prismatic_qwen25
path: pretrained_models/prism-qwen25-extra-dinosiglip-224px-0_5b
tokenizer_path: null    # null = <path>/tokenizer
vision_parts: null      # e.g. {dino: pretrained_models/dinov2-with-registers-large, siglip: pretrained_models/siglip-so400m-patch14-224}
num_cameras: 2
dtype: bfloat16
freeze_lm_head: true
lora:                   # paper: r=64, alpha=128, all linear layers
  enabled: ${oc.select:lora_for_finetune.${oc.select:policy.finetune,lora},true}  # follows policy.finetune (train.yaml); true loaded alone
  r: 64
  alpha: 128
  dropout: 0.0
