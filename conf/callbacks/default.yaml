# A dict of named _target_ nodes: override one by key, drop one with callbacks.NAME=null.
model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "step_{step:06d}"
  auto_insert_metric_name: false
  every_n_train_steps: 500      # periodic checkpoints (plus last.ckpt)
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
