# The embedded default: the Prismatic-style composite at a tiny size, pretrained by
# `python train.py +experiment=pretrain_vlm` and shipped in src/anchoralign/assets/tiny_vlm/.
_target_: anchoralign.models.backbones.factory.tiny_vlm
path: null              # null = the shipped weights; or a backbone folder written by pretraining
pretrained: true        # false = random init (tests, ablations)
num_cameras: 2
freeze_lm_head: true    # alignment reads through the frozen LM head
# LoRA on every linear layer but the LM head. The paper's r=64 on d=896 is r/d ~ 7%; the tiny LM has
# d=128, so r=8 (6%) keeps the same relative capacity; alpha = 2r keeps the paper's scale of 2.
lora:
  enabled: ${oc.select:lora_for_finetune.${oc.select:policy.finetune,lora},true}  # follows policy.finetune (train.yaml); true loaded alone
  r: 8
  alpha: 16
  dropout: 0.0
