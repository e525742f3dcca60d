task: policy
seed: 1
warmup_seed: 0
ckpt_path: null
auto_resume: true
eval_at_end: false
num_threads: 1
tags:
- anchor_only
lora_for_finetune:
  lora: true
  full: false
  frozen: false
eval:
  _target_: anchoralign.evaluation.after_training.EvaluateAfterTraining
  benchmark: ${oc.select:data.benchmark,null}
  episodes: null
  workers: 2
  replan_every: 4
  max_steps: null
  videos_per_cell: 2
  seed: null
  progress: true
data:
  _target_: anchoralign.data.datamodule.AnchorAlignDataModule
  benchmark: tabletop
  root: ${oc.select:paths.data_dir,data}/tabletop
  source:
    _target_: anchoralign.data.lerobot.reader.LeRobotSource
    _partial_: true
    cameras:
      front: observation.images.front
      wrist: observation.images.wrist
    state_key: observation.state
    action_key: action
  chunk_size: ${oc.select:action_head.chunk_size,8}
  batch_size: 16
  num_workers: 2
  val_num_workers: 1
  val_fraction: 0.1
  seed: ${oc.select:seed,0}
  split_seed: ${oc.select:warmup_seed,${oc.select:seed,0}}
  image_size: null
  norm_stats: compute
  augment:
    _target_: anchoralign.data.transforms.ImageAugment
    crop_area: 1.0
    brightness: 0.2
    contrast:
    - 0.8
    - 1.2
    saturation:
    - 0.8
    - 1.2
    hue: 0.05
  collect:
    n_episodes: 300
    seed: 0
    image_size: 128
    workers: 2
    aim_noise: 0.0
    dart_noise: 0.0
    regrasp_fraction: 0.0
backbone:
  _target_: anchoralign.models.backbones.factory.tiny_vlm
  path: null
  pretrained: true
  num_cameras: 2
  freeze_lm_head: true
  lora:
    enabled: ${oc.select:lora_for_finetune.${oc.select:policy.finetune,lora},true}
    r: 8
    alpha: 16
    dropout: 0.0
action_head:
  _target_: anchoralign.models.heads.BridgeAttentionHead
  _partial_: true
  chunk_size: 8
  action_dim: 7
  hidden_dim: null
  num_heads: 4
objective:
  lambda_anchor: 0.1
  lambda_align: 0.0
  tau: 0.15
  label_space: raw
  anchor_layers: all
  anchor_reduction: mean
  anchor_input: teacher_towers
ablation:
  name: none
policy:
  num_action_queries: 16
  finetune: lora
  raw_features: vision
  use_proprio: true
  locator:
    token_layer: 0
    width: 64
    camera: 0
    read_at: first
    token_positions: true
    refine_camera: 1
    refine_radius: 0.06
    refine_height:
    - 0.07
    - 0.14
    relative: true
optim:
  lr: 0.0002
  weight_decay: 0.01
  betas:
  - 0.9
  - 0.999
  warmup_steps: 0
  schedule: constant
  min_lr_ratio: 0.1
  head_lr_scale: 0.1
trainer:
  _target_: lightning.pytorch.Trainer
  default_root_dir: ${paths.output_dir}
  accelerator: cpu
  devices: 1
  num_nodes: 1
  precision: 32-true
  max_steps: 300
  max_epochs: -1
  log_every_n_steps: 10
  val_check_interval: 150
  check_val_every_n_epoch: null
  limit_val_batches: 4
  num_sanity_val_steps: 0
  gradient_clip_val: 1.0
  enable_progress_bar: true
  deterministic: false
callbacks:
  model_checkpoint:
    _target_: lightning.pytorch.callbacks.ModelCheckpoint
    dirpath: ${paths.output_dir}/checkpoints
    filename: step_{step:06d}
    auto_insert_metric_name: false
    every_n_train_steps: 100
    save_top_k: -1
    save_last: true
    save_on_train_epoch_end: false
    save_on_exception: true
  exact_resume:
    _target_: anchoralign.training.resume.ExactResume
  throughput:
    _target_: anchoralign.training.callbacks.ThroughputMonitor
    window: 10
  progress_bar:
    _target_: lightning.pytorch.callbacks.TQDMProgressBar
    refresh_rate: 10
  vqa_retention:
    _target_: anchoralign.analysis.vqa_retention.VQARetention
    every_n_steps: 100
    scorer_kwargs:
      corpus: ${oc.select:paths.data_dir,data}/vqa
      split: heldout
      max_items: 300
      generate_scenes: 300
      generate_image_size: 128
  head_warmup:
    _target_: anchoralign.training.head_warmup.HeadWarmup
    steps: 2500
    batch_size: 64
    lr: 0.001
    augmented_views: 0
    frame_stride: 1
    cache_batch_size: 32
    seed: ${oc.select:warmup_seed,${oc.select:seed,0}}
    locator_scenes: 3000
    locator_steps: 6000
    locator_batch_size: 64
    locator_lr: 0.001
    locator_robot_noise:
    - 0.02
    - 0.15
    locator_restarts: 3
    hover_scenes: 6000
    hover_steps: 6000
    hover_radius: 0.06
    hover_yaw_range: 1.0
    store: ${oc.select:paths.data_dir,data}/warm_starts
logger:
  tensorboard:
    _target_: lightning.pytorch.loggers.TensorBoardLogger
    save_dir: ${paths.output_dir}
    name: tb
    version: ''
    default_hp_metric: false
paths:
  root_dir: ${hydra:runtime.cwd}
  data_dir: ${paths.root_dir}/data
  log_dir: ${paths.root_dir}/outputs
  output_dir: ${hydra:runtime.output_dir}
grid_name: grid300
skip_if_done: true
after_train:
  paper:
    _target_: anchoralign.analysis.paper_run.evaluate_run
    benchmarks:
      tabletop: 20
      tabletop_pro: 2
      tabletop_plus: 1
      tabletop_semantic: 2
    alignment_benchmark: tabletop_pro
    workers: 1
    max_steps: null
    device: cpu
    analyses:
      cka:
        max_episodes: 10
        frames_per_episode: 8
        random_baseline: false
      probes:
        max_episodes: 20
        frames_per_episode: 8
        include_pretrained: false
      diagnostic:
        mode: dataset
        language_probe: align_head
        axes:
        - direction
        max_episodes: 10
