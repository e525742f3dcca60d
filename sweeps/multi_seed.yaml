# @package _global_
# The paper's multi-seed table: 5 training seeds of the BC baseline and of the full method (10 jobs).
#   python train.py -m +sweep=multi_seed
#   python train.py -m +sweep=multi_seed hydra/launcher=slurm      # one SLURM array task per job
#   python analyze.py analysis=aggregate dir=<the multirun dir>    # mean ± std over seeds per arm
hydra:
  sweeper:
    params:
      +experiment: bc_baseline,anchor_align
      seed: 0,1,2,3,4
