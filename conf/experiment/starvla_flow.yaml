# @package _global_
# The StarVLA arm: AnchorAlign with the GR00T-style flow-matching DiT head. On a machine with the
# weights add `backbone=qwen25_vl_3b`; the embedded default keeps the tiny VLM.
defaults:
  - override /action_head: flow_matching_dit
  - override /objective: anchor_align
tags: [starvla_flow]
