# @package _global_
# Pretrain the tiny VLM on the embedded world's VQA/caption corpus, from nothing (the corpus is
# rendered when absent):
#   python train.py +experiment=pretrain_vlm [pretrain.install=true]
# One command rebuilds src/anchoralign/assets/tiny_vlm/ (install=true copies <run>/export/backbone
# there): tower_steps of dense vision supervision, then the VQA next-token loss with the dense terms
# kept (training/pretrain_vlm.py). It runs on the shared trainer / callbacks / logger groups: an
# interrupted run resumes from <run>/checkpoints/last.ckpt when started again in the same run dir
# (hydra.run.dir=<run>), the order of batches after the resume point excepted.
# Two processes of one torch thread each (trainer=ddp_cpu; docs/design.md §6.1): each takes scenes_per_batch
# scenes a step from its half of the corpus, so a step sees 16 scenes. trainer=default runs one process,
# trainer=ddp the GPUs. Each process holds the corpus in memory (~8.7 GB for the 16,000 scenes).
defaults:
  - override /trainer: ddp_cpu

task: pretrain_vlm
seed: 0
tags: [pretrain_vlm]
eval_at_end: false

trainer:
  max_steps: 6300               # 3,000 tower steps + 3,300 VQA steps (~1.1 s each, 16 scenes on two processes)
  val_check_interval: 500       # steps between validation passes (loss + greedy accuracy)
  limit_val_batches: 4
  gradient_clip_val: 1.0

callbacks:
  vqa_retention: null           # that callback scores a policy's backbone; pretraining scores itself
  exact_resume: null            # its loaders are the policy datamodule's
  model_checkpoint:
    every_n_train_steps: 500
    save_top_k: 1               # a checkpoint is ~10 MB; keep the newest (plus last.ckpt)

pretrain:
  corpus_dir: data/vqa          # relative to the launch directory; generated when absent
  generate: true                # build the corpus with anchoralign.data.vqa.collect_vqa if missing
  n_scenes: 16000               # 15,000 train / 1,000 held-out scenes (~6 min to render at 128 px)
  corpus_seed: 0
  corpus_workers: 2             # rendering processes (the same corpus for any count; fit() has not started the second rank yet)
  image_size: 128               # 64 px objects are ~5 px blobs; at 128 a mug's handle shows
  heldout_fraction: 0.0625
  train_split: train
  eval_split: heldout
  max_train_items: null
  max_eval_items: null
  num_cameras: 2
  patch_size: 16                # towers' patch in image pixels: an 8x8 grid, 64 LM tokens per image
  conv_stem: [16, 32, 64]       # conv stages before each tower (stride 8): the towers patchify a 16x16 map
  coord_channels: true          # x, y channels into the stem (the tokens carry where they are)
  projector_merge: 1            # k x k patch merger before the projector; patch 4 + merge 2 keeps 64 tokens/image
  scenes_per_batch: 8          # per process: 8 scenes x ~23 questions, packed one sequence per scene
  eval_batch_size: 128
  max_eval_questions: null
  lr: 1.0e-3                    # at 3e-3 the vision-needle probe stayed at chance (experiments/vision_needle.py)
  vision_lr_scale: 0.3          # stage 2: towers + projector at 0.3x (the dense terms keep the projector in place)
  patch_loss_weight: 1.0        # dense per-patch colour / kind / 3-D position targets on the projected patches
  geometry_loss_weight: 1.0     # the 3-D position + height term's weight inside the dense loss
  referent_loss_weight: 1.0     # the LM's state at each answer regresses where the things its question names are
                                # (1,000 steps on from the previous asset: 77.5 % held out with it, 72.8 % without)
  referent_positions: all       # all: every position that predicts an answer token; first: each question's first
                                # (77.7 %: "where" 82 against 68 %, "exist" 80 against 99 %; experiments/README.md)
  tower_steps: 3000             # stage 1: the dense targets alone (the LM does not run; ~4 steps/s)
  loss_weighting: question      # per-question mean: a caption weighs as much as a one-word answer
  weight_decay: 0.01
  warmup_steps: 60
  max_time_min: 80              # safety cap on a shared CPU (the schedule assumes trainer.max_steps)
  val_generate_items: 256
  num_threads: 1               # per process: on a shared 2-core CPU one thread is ~10x faster than two (no barrier
                               # stalls); the second core runs the second DDP process
  progress: true
  install: false
  init_from: null                # a backbone folder to continue from (null = random init)
  results:                      # writes the final held-out score as <run>/eval/vqa/results.{json,md} (null: metrics.json only)
    _target_: anchoralign.evaluation.vqa.save_vqa_results
    _partial_: true
