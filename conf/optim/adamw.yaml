# The optimiser and its schedule (training/module.py OptimConfig; schedules from transformers).
# AdamW as VLA-Adapter (lr 2e-4, wd 0.01, constant).
#   python train.py optim.lr=1e-4 optim.schedule=cosine optim.warmup_steps=100
lr: 2.0e-4
weight_decay: 0.01
betas: [0.9, 0.999]
warmup_steps: 0         # linear warmup from 0 over these steps (transformers' convention)
schedule: constant      # constant | cosine (to min_lr_ratio * lr at trainer.max_steps)
min_lr_ratio: 0.1
# lr multiplier for the new modules (action head, queries, proprio projector, W_proj). 0.1: the head
# arrives warmed up (callbacks.head_warmup, LP-FT), and finetuning then moves it little: 13/50 on
# tabletop where 1.0 gave 8/50 (benchmark seed 0; experiments/README.md, "locator_reads").
# Set 1.0 when the warm-up is off (callbacks.head_warmup.steps=0): the head then learns here alone.
head_lr_scale: 0.1
