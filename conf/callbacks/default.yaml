# A dict of named _target_ nodes: override one by key, drop one with callbacks.NAME=null.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "step_{step:06d}"
  auto_insert_metric_name: false
  every_n_train_steps: 100      # periodic checkpoints (plus last.ckpt)
  save_top_k: -1
  save_last: true
  save_on_train_epoch_end: false
  save_on_exception: true       # a preempted (SIGTERM) or crashing run saves its current step
exact_resume:                   # resumed runs see the same batches as an uninterrupted run
  _target_: anchoralign.training.resume.ExactResume
throughput:
  _target_: anchoralign.training.callbacks.ThroughputMonitor
  window: 10
progress_bar:
  _target_: lightning.pytorch.callbacks.TQDMProgressBar
  refresh_rate: 10
vqa_retention:                  # held-out VQA accuracy of the backbone during finetuning (forgetting)
  _target_: anchoralign.analysis.vqa_retention.VQARetention
  every_n_steps: 100
  scorer_kwargs:
    corpus: ${oc.select:paths.data_dir,data}/vqa
    split: heldout
    max_items: 300              # questions per scoring (a few seconds on a CPU)
    generate_scenes: 300        # render a small corpus when the folder is missing (~15 s)
    generate_image_size: 128    # at the tiny VLM's input size
head_warmup:                    # LP-FT: the new action head first trains on cached backbone features (training/head_warmup.py)
  _target_: anchoralign.training.head_warmup.HeadWarmup
  # 2,500 cached steps at batch 64: val L_action 0.097 where 600 uncached LoRA steps reached 0.17
  # (docs/design.md §6.8); ~3 steps/s on one core after a cache of the train frames
  steps: 2500                   # 0: off
  batch_size: 64
  lr: 1.0e-3
  augmented_views: 0            # extra cached passes through the train augmentation
  # cache every N-th demo frame, the wrist refinement's answer held for the N - 1 frames between (as a rollout
  # re-reading every N steps holds it). 4 caches 3,864 of the 200 demos' 15,190 frames (155 s beside one job,
  # where every frame took 414-1,492 s beside one to three) and got 78/100 at benchmark seed 1, where every
  # frame gave 82/100: not adopted under the rule set before the run (>= 80; experiments/README.md,
  # "frame stride")
  frame_stride: 1
  cache_batch_size: 32          # frames per backbone pass while caching
  seed: ${oc.select:warmup_seed,${oc.select:seed,0}}  # conf/train.yaml: warmup_seed
  # the policy's target locator (policy.locator): rendered scenes, ~28 ms each to render + ~22 ms to
  # cache here; its held-out error is logged as warmup/locator_heldout_*_cm
  locator_scenes: 3000
  locator_steps: 6000           # ~2 min; held out 2.3-2.7 cm where 3,000 steps gave 3.2-3.7 (7,200 scenes instead
                                # of 2,700: 0.0-0.2 cm better; experiments/README.md, "locator_reads")
  locator_batch_size: 64
  locator_lr: 1.0e-3
  locator_robot_noise: [0.02, 0.15]   # joint noise range (rad): wider than the episodes' 0.02, for the wrist view
  # fits from 3 initial draws, the lowest held-out target error kept: on the same 3,000 scenes one draw of three
  # pointed at the wrong object (11.7 cm held out, the others 1.23 cm), and a run whose locator ended at 3.1 cm
  # succeeded 48/100 (experiments/README.md, "locator_seeds"); each extra fit ~2 min here
  locator_restarts: 3
  # the wrist refinement's scenes (policy.locator.refine_camera only): the gripper placed by inverse
  # kinematics above the target, within hover_radius (m), its heading turned up to hover_yaw_range (rad).
  # 6,000 scenes on a 6 cm disc: held-out offset 0.96 cm, and 82/100, 83/100, 85/100 at benchmark seeds
  # 1, 2, 3 where 3,000 on 8 cm (1.49 cm) gave 84, 70, 78/100; chosen at seed 3 (experiments/README.md,
  # "hover scenes")
  hover_scenes: 6000
  hover_steps: 6000
  hover_radius: 0.06
  hover_yaw_range: 1.0
  # cache the demo frames in a second (forked) process while this one renders and fits the locator's scenes:
  # the same warm-up, the second core no longer idle (training/head_warmup.py, ForkedDemoCache)
  parallel_cache: true
  store: ${oc.select:paths.data_dir,data}/warm_starts  # finished warm-ups by what they read (training/warm_start.py):
                                # a grid seed's arms and re-runs load one instead of recomputing it; null: off
