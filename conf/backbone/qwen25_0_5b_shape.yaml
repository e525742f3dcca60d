# Cost benchmarks only (python -m anchoralign.benchmarks.train_cost backbone=qwen25_0_5b_shape):
# VLA-Adapter's Prismatic layout with the real Qwen2.5-0.5B decoder, random weights, small
# vision towers (width 64, 2 blocks) on the real 14-px patch grid. Not a model to train.
_target_: anchoralign.benchmarks.shapes.qwen25_0_5b_shape
image_size: 224         # 224 = VLA-Adapter's 256 patches per camera; 112 = 64 (a faster CPU run)
num_cameras: 2
tower_width: 64
tower_layers: 2
num_layers: 24          # Qwen2.5-0.5B's depth; the CPU benchmark preset runs 4 (floor within 0.5%)
freeze_lm_head: true
lora:                   # paper: r=64, alpha=128, all linear layers
  enabled: ${oc.select:lora_for_finetune.${oc.select:policy.finetune,lora},true}  # follows policy.finetune (train.yaml); true loaded alone
  r: 64
  alpha: 128
  dropout: 0.0
