# Multi-GPU data parallel; `trainer.devices=N` (and num_nodes on SLURM, launched with srun).
defaults:
  - default
accelerator: gpu
devices: 4
strategy: ddp_find_unused_parameters_true   # VLA-Adapter's DDP setting; an unused term's weights stay consistent
precision: bf16-mixed
num_nodes: 1
