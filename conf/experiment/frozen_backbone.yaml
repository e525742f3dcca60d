# @package _global_
# VLA-Adapter [Frozen]: the VLM is frozen, only the action head (+ queries' proprio path) trains.
defaults:
  - override /objective: bc
backbone:
  lora:
    enabled: false
policy:
  finetune: frozen
tags: [frozen_backbone]
