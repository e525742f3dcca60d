# @package _global_
# Regularization control "Shuffle": AnchorAlign with a fixed derangement of the direction words.
defaults:
  - override /objective: anchor_align
  - override /ablation: shuffle
tags: [ablation_shuffle]
