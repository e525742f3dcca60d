# @package _global_
# λ_anchor × λ_align around the paper's setting (λ_anchor = 0.1, λ_align = 0.02), 3 x 3 = 9 jobs.
#   python train.py -m +sweep=lambda_grid
#   python train.py -m +sweep=lambda_grid objective.lambda_align=0.01,0.02   # narrow one axis
hydra:
  sweeper:
    params:
      +experiment: anchor_align
      objective.lambda_anchor: 0.03,0.1,0.3
      objective.lambda_align: 0.005,0.02,0.08
