# @package _global_
# Pretrain the tiny VLM on the embedded world's VQA/caption corpus:
#   python train.py +experiment=pretrain_vlm [pretrain.install=true]
# This is stage 1 of src/anchoralign/assets/tiny_vlm/; its pretrain_metrics.json lists the later stages
# (this recipe again with pretrain.init_from=<previous run>/export/backbone). install=true copies
# <run>/export/backbone there.
task: pretrain_vlm
seed: 0

pretrain:
  corpus_dir: data/vqa          # relative to the launch directory; generated when absent
  generate: true                # build the corpus with anchoralign.data.vqa.collect_vqa if missing
  n_scenes: 6000
  corpus_seed: 0
  image_size: 64
  heldout_fraction: 0.1
  train_split: train
  eval_split: heldout
  max_train_items: null
  max_eval_items: null
  num_cameras: 2
  patch_size: 8                 # towers' patch (a fresh model only; init_from keeps its own)
  projector_merge: 1            # k x k patch merger before the projector; patch 4 + merge 2 keeps 64 tokens/image
  scenes_per_batch: 8          # a batch is 8 scenes x ~19 questions, packed one sequence per scene
  eval_batch_size: 128
  max_eval_questions: null
  lr: 1.0e-3                    # at 3e-3 the vision-needle probe stayed at chance (benchmarks/vision_needle.py)
  vision_lr_scale: 0.1          # towers + projector train at 0.1x the LM's lr (same reason)
  patch_loss_weight: 0.0        # > 0: dense per-patch colour/kind targets on the projected patches (corpus v2)
  loss_weighting: question      # per-question mean: a caption weighs as much as a one-word answer
  weight_decay: 0.01
  warmup_steps: 60
  max_steps: 2400               # ~24 min on one CPU thread
  max_time_min: 45              # safety cap on a shared CPU (the schedule assumes max_steps)
  grad_clip: 1.0
  val_every: 300                # steps between validation passes (loss + greedy accuracy)
  val_batches: 4
  val_generate_items: 256
  accelerator: cpu              # auto: a GPU when there is one (the same recipe, minutes instead of hours)
  num_threads: 1               # on a shared 2-core CPU one thread is ~10x faster than two (no barrier stalls)
  progress: true
  install: false
  init_from: null                # a backbone folder to continue from (null = random init)
