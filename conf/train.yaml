# @package _global_
# The main job: finetune a VLA policy on the embedded tabletop world with AnchorAlign.
#   python train.py                               # = make train (collects the demos when absent)
#   python train.py +experiment=bc_baseline       # any conf/experiment/*.yaml (overrides only)
#   python train.py action_head=flow_matching_dit ablation=shuffle trainer.max_steps=100
defaults:
  - _self_
  - data: tabletop
  - backbone: tiny_vlm
  - action_head: bridge_attention
  - objective: anchor_align
  - ablation: none
  - trainer: default
  - callbacks: default
  - logger: tensorboard
  - paths: default
  - hydra: default
  - optional local: default
  # Experiments are an opt-in overlay appended at the end by `+experiment=NAME` (docs/design.md §2).
  # An `experiment: null` entry here would make Hydra refuse `+experiment=NAME` ("Multiple values").

task: policy              # policy | pretrain_vlm (+experiment=pretrain_vlm)
seed: 0
ckpt_path: null           # a .ckpt to resume from, or `last`
auto_resume: true         # resume <run dir>/checkpoints/last.ckpt when it exists (requeued jobs)
eval_at_end: true         # roll out on eval.benchmark after training; false skips it
num_threads: 1            # torch intra-op threads: 1 (2 threads on 2 shared cores spin at barriers: 1.3 s vs 9-17 s per step measured)
tags: [anchor_align]

policy:                   # anchoralign.models.policy.VLAPolicy
  num_action_queries: 16  # appended learned queries (VLA-Adapter: 64 on Qwen2.5-0.5B)
  finetune: lora          # lora | full | frozen (must agree with backbone.lora.enabled)
  raw_features: vision    # raw VLM states the Bridge Attention reads: vision | vision_text
  use_proprio: true

optim:                    # AdamW as VLA-Adapter (lr 2e-4, wd 0.01, constant)
  lr: 2.0e-4
  weight_decay: 0.01
  betas: [0.9, 0.999]
  warmup_steps: 0
  schedule: constant      # constant | cosine
  min_lr_ratio: 0.1
  head_lr_scale: 1.0      # lr multiplier for the new modules (action head, queries, proprio projector, W_proj)

eval:
  benchmark: tabletop     # conf/benchmark/<name>.yaml
  episodes: null          # per cell; null = the benchmark's default
  workers: 2
  replan_every: null      # null: execute the K-action chunk open-loop; k: replan every k steps
  videos_per_cell: 2
  max_steps: null         # per episode; null = the benchmark's horizon
  seed: null
  progress: true
