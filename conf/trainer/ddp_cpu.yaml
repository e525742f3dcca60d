# DDP on CPU processes with the gloo backend: the multi-GPU code path, testable on a laptop.
#   python train.py trainer=ddp_cpu                 # 2 processes (Lightning re-runs train.py for rank 1)
# Under `-m` (Hydra multirun) use trainer.strategy=ddp_spawn: the re-run would repeat the whole sweep.
defaults:
  - default
accelerator: cpu
devices: 2
num_nodes: 1
strategy: ddp_find_unused_parameters_true   # as trainer=ddp: BC arms measure L_align without training its head
