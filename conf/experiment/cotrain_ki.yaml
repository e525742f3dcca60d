# @package _global_
# Co-training + Knowledge Insulation (the paper's reimplementation of Driess et al. 2025 on
# VLA-Adapter): LoRA; VQA co-training as +experiment=cotrain; the L1 action head reads the backbone
# through a stop-gradient; the backbone learns actions only as FAST tokens through the LM head.
#   L = L_action(head only) + lambda_vqa * L_vqa + lambda_fast * L_FAST
defaults:
  - cotrain
  - _self_
objective:
  lambda_fast: 1.0
policy:
  insulate_action_head: true
  action_tokens: ${fast.vocab_size}   # FAST rows appended to the LM vocabulary (models/action_tokens.py)
fast:                     # data/fast_tokenizer.py, fitted on the train split's chunks at the start of a run
  scale: 10.0             # FAST's default quantisation (1 / scale per DCT coefficient)
  vocab_size: 256         # BPE size; FAST uses 1024 on large datasets (5.4 vs 3.7x compression measured here)
tags: [cotrain_ki]
