# @package _global_
# The no-VLM baseline (models/cnn_policy.py): a FiLM CNN with spatial-softmax keypoints, trained from
# scratch on the same demos with the VLA's masked L1 (Diffusion Policy's / robomimic's recipe for pixel
# policies from ~100-200 demos: GroupNorm, random shifts, keypoints, chunks executed in part). It reads
# no VLM, so the VLM callbacks are off and there is no VQA or CKA to measure; its success beside the VLA
# arms says what the pretrained VLM is worth with this many demos.
#   python train.py +experiment=cnn_baseline [eval.episodes=100 eval.seed=2]
task: cnn_policy
cnn_policy:
  _target_: anchoralign.models.cnn_policy.CNNPolicyConfig
  channels: [32, 64, 128]   # 64 px -> 8x8 maps for the keypoints to point on
  pool: spatial_softmax
  keypoints: 32
  groups: 8
  width: 512
data:
  image_size: 64            # the 128 px frames resized: 4x fewer pixels per step
  batch_size: 64
  augment:
    crop_area: 0.9          # random shifts (the rollout centre-crops the same area)
optim:
  lr: 3.0e-4
  weight_decay: 1.0e-4
  warmup_steps: 250
  schedule: cosine
  min_lr_ratio: 0.01
  head_lr_scale: 1.0        # one group: every parameter is new
trainer:
  max_steps: 5000
  val_check_interval: 500
callbacks:
  head_warmup: null
  vqa_retention: null
tags: [cnn_baseline]
