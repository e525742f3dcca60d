# @package _global_
# VLA-Adapter [Frozen]: the VLM is frozen, only the action head (+ queries' proprio path) trains.
defaults:
  - override /objective: bc
policy:
  finetune: frozen       # no LoRA adapters either (backbone.lora.enabled follows policy.finetune)
tags: [frozen_backbone]
