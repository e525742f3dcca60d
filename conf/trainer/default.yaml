# Lightning Trainer; training counts steps. The default recipe is sized for a 2-core laptop CPU.
_target_: lightning.pytorch.Trainer
default_root_dir: ${paths.output_dir}
accelerator: cpu
devices: 1
num_nodes: 1
precision: 32-true
max_steps: 300              # finetuning steps after the head warm-up (callbacks.head_warmup)
max_epochs: -1
log_every_n_steps: 10
val_check_interval: 150   # global steps between validation passes (check_val_every_n_epoch: null)
check_val_every_n_epoch: null
limit_val_batches: 4
num_sanity_val_steps: 0
gradient_clip_val: 1.0
enable_progress_bar: true
deterministic: false
