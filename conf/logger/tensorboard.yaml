# TensorBoard under <run dir>/tb/: every loss term (train/loss_action, train/loss_anchor,
# train/loss_align, train/loss), train/lr, train/samples_per_s, align accuracy, eval results.
tensorboard:
  _target_: lightning.pytorch.loggers.TensorBoardLogger
  save_dir: ${paths.output_dir}
  name: tb
  version: ""
  default_hp_metric: false
