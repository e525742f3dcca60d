# @package _global_
# AnchorAlign, the paper's full method (the default): L_action + 0.1 L_anchor + 0.02 L_align.
defaults:
  - override /objective: anchor_align
  - override /ablation: none
tags: [anchor_align]
