# @package _global_
# Regularization control "Scatter": AnchorAlign with six meaningless target words.
defaults:
  - override /objective: anchor_align
  - override /ablation: scatter
tags: [ablation_scatter]
