# StarVLA's backbone: native Qwen2.5-VL with its tokenizer/image processor, from a local folder or hub id.
_target_: anchoralign.models.backbones.factory.qwen25_vl
name_or_path: Qwen/Qwen2.5-VL-3B-Instruct
num_cameras: 2
dtype: bfloat16
attn_implementation: sdpa
image_pixels: 50176     # 224x224 -> 64 visual tokens per image
freeze_lm_head: true
lora:
  enabled: ${oc.select:lora_for_finetune.${oc.select:policy.finetune,lora},true}  # follows policy.finetune (train.yaml); true loaded alone
  r: 64
  alpha: 128
  dropout: 0.0
