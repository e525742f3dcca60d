# @package _global_
# The paper's ablation and regularisation-control table, one job per arm (7 jobs):
#   BC | frozen backbone | anchoring only | alignment only | AnchorAlign (full) | Shuffle | Scatter
#   python train.py -m +sweep=ablation_grid
#   python train.py -m +sweep=ablation_grid seed=0,1,2,3,4     # 7 arms x 5 seeds
#   python analyze.py analysis=aggregate dir=<the multirun dir>
hydra:
  sweeper:
    params:
      +experiment: bc_baseline,frozen_backbone,anchor_only,align_only,anchor_align,ablation_shuffle,ablation_scatter
