# Fully sharded data parallel (parameters, gradients and optimizer state sharded over GPUs), for
# backbones whose full finetuning does not fit one GPU with DDP (e.g. backbone=qwen25_vl_3b
# policy.finetune=full). Each decoder layer is one FSDP unit.
#   python train.py trainer=fsdp trainer.devices=8
defaults:
  - default
accelerator: gpu
devices: 4
num_nodes: 1
precision: bf16-mixed
strategy:
  _target_: lightning.pytorch.strategies.FSDPStrategy
  sharding_strategy: FULL_SHARD
  # Shard per transformer block: the Qwen2 decoder layers (tiny VLM, Prismatic-Qwen2.5-0.5B) and
  # Qwen2.5-VL's decoder layers and vision blocks (StarVLA's backbone).
  auto_wrap_policy:
    _target_: torch.distributed.fsdp.wrap.ModuleWrapPolicy
    module_classes:
      - _target_: hydra.utils.get_class
        path: transformers.models.qwen2.modeling_qwen2.Qwen2DecoderLayer
      - _target_: hydra.utils.get_class
        path: transformers.models.qwen2_5_vl.modeling_qwen2_5_vl.Qwen2_5_VLDecoderLayer
      - _target_: hydra.utils.get_class
        path: transformers.models.qwen2_5_vl.modeling_qwen2_5_vl.Qwen2_5_VLVisionBlock
  # Frozen teacher/LM-head weights sit beside trainable LoRA weights in one unit.
  use_orig_params: true
  state_dict_type: full          # last.ckpt stays one file that eval.py and resume read
  cpu_offload: false
