# @package _global_
# Multi-seed statistics of a multirun: mean ± std per arm over seeds, with n (the paper's multi-seed table).
#   python analyze.py analysis=aggregate dir=outputs/policy/multiruns/<time>
# Reads each job's metrics.json and eval/*/results.json; an arm is a job's varying overrides minus
# the seed. Writes aggregate.{md,csv,json} into this analysis run dir and into `dir` itself.
dir: ???
analysis:
  _target_: anchoralign.analysis.aggregate.run_aggregate
  dir: ${dir}
  metrics: null            # fnmatch patterns of the metrics kept (null: every scalar)
  table:                   # the metrics shown in aggregate.md (CSV/JSON keep all)
    - final/train/loss
    - final/train/loss_action
    - final/val/*
    - eval/*/pooled
    - eval/*/mean_over_cells
    - eval/*/per_axis/*/success_rate
  digits: 4
  write_to_dir: true
