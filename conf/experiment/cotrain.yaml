# @package _global_
# VQA co-training (the usual knowledge-preservation recipe, paper "Baselines"): standard BC on the
# robot batch plus, every step, a VQA batch through the LM head (L = L_action + lambda_vqa * L_vqa).
# The two heads are never supervised on the same observation (the paper's misalignment claim).
#   python train.py +experiment=cotrain [cotrain.corpus=PATH] [cotrain.batch_size=16]
defaults:
  - override /objective: bc
objective:
  lambda_vqa: 1.0
cotrain:
  # null: the embedded corpus <data_dir>/vqa, its train split (rendered, generate_scenes, when missing;
  # the same corpus VQA retention scores on its held-out split). A PATH is a corpus folder or a
  # LLaVA-style .json (data/vqa_cotrain.py) and is never rendered: a wrong path fails before training.
  corpus: null
  format: auto            # auto | anchoralign | llava
  split: train            # the embedded corpus: train only (heldout is what retention scores)
  image_root: null        # llava: image paths are relative to this (default: the JSON's folder)
  batch_size: 16          # VQA items per step (paper: 16 beside a robot batch of 32)
  image_size: null        # null: the robot data's image size
  max_items: null
  generate_scenes: 300
  seed: ${seed}
tags: [cotrain]
