# @package _global_
# Anchoring only (the paper's "Anchor VLA"): L_action + 0.1 L_anchor.
defaults:
  - override /objective: anchor_align
objective:
  lambda_align: 0.0
tags: [anchor_only]
