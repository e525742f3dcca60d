# @package _global_
# Standard BC (VLA-Adapter): LoRA finetuning with L_action only.
defaults:
  - override /objective: bc
tags: [bc_baseline]
