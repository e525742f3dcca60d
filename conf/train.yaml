# @package _global_
# The main job: finetune a VLA policy on the embedded tabletop world with AnchorAlign.
#   python train.py                               # = make train (collects the demos when absent)
#   python train.py +experiment=bc_baseline       # any conf/experiment/*.yaml (overrides only)
#   python train.py action_head=flow_matching_dit ablation=shuffle trainer.max_steps=100
defaults:
  - _self_
  - data: tabletop
  - backbone: tiny_vlm
  - action_head: bridge_attention
  - objective: anchor_align
  - ablation: none
  # conf/vla_policy/: the VLAPolicy around the backbone, at `policy` (policy.raw_features=...). The group
  # is not named `policy`: eval.py's `policy=ws://HOST:PORT` would then parse as a group choice.
  - vla_policy@policy: vla_adapter
  - optim: adamw              # conf/optim/: optimiser and lr schedule
  - rollout@eval: default     # conf/rollout/: how the evaluation after training rolls out (eval.episodes=N ...)
  - trainer: default
  - callbacks: default
  - logger: tensorboard
  - paths: default
  - hydra: default
  - optional local: default
  # Experiments are an opt-in overlay appended at the end by `+experiment=NAME` (docs/design.md §2).
  # An `experiment: null` entry here would make Hydra refuse `+experiment=NAME` ("Multiple values").

task: policy              # policy | pretrain_vlm (+experiment=pretrain_vlm) | cnn_policy (+experiment=cnn_baseline)
seed: 0
# The seed of everything the head warm-up reads and draws: the policy's new modules (head, queries,
# locator), the train/val split (data.split_seed) and the warm-up's scenes and batches
# (callbacks.head_warmup.seed). The run's seed unless set. A grid that fixes it shares one warm-up
# across its seeds (conf/sweep/paper.yaml); the seed then varies finetuning alone (LoRA's A, batch
# order, augmentation).
warmup_seed: ${seed}
ckpt_path: null           # a .ckpt to resume from, or `last`
auto_resume: true         # resume <run dir>/checkpoints/last.ckpt when it exists (requeued jobs)
eval_at_end: true         # roll out on eval.benchmark after training (skipped when the data names none); false skips it
num_threads: 1            # torch intra-op threads: 1 (2 threads on 2 shared cores spin at barriers: 1.3 s vs 9-17 s per step measured)
tags: [anchor_align]

# LoRA adapters exist exactly in the arm that trains them: every conf/backbone/*.yaml reads
# lora.enabled from this table by policy.finetune (conf/vla_policy/), so the two cannot disagree.
lora_for_finetune: {lora: true, full: false, frozen: false}

eval:                     # the evaluation after training (eval_at_end); rollout settings: conf/rollout/
  _target_: anchoralign.evaluation.after_training.EvaluateAfterTraining
  benchmark: ${oc.select:data.benchmark,null}  # conf/benchmark/<name>.yaml; the data's own world (null: none, no evaluation)
