# @package _global_
# Alignment only (the paper's "Align VLA"): L_action + 0.02 L_align.
defaults:
  - override /objective: anchor_align
objective:
  lambda_anchor: 0.0
tags: [align_only]
