# @package _global_
# The results report of a paper grid (`python train.py -m +sweep=paper`): success per arm and suite,
# VQA retention, CKA and probe R² per layer, alignment vs success, cost per arm, wall time, and the
# claims table (analysis/claims.py defines "holds" / "not shown" / "does not hold").
#   python analyze.py analysis=report dir=outputs/paper/grid
#   python analyze.py analysis=report dir=outputs/paper/grid train_cost=cost_tiny.json
# Writes report.md, report.json, PNG figures and tb/ into this analysis run dir and <dir>/report/.
dir: ???
train_cost: null           # a `python -m anchoralign.benchmarks.train_cost out=PATH` result to add to the cost section
analysis:
  _target_: anchoralign.analysis.paper_report.run_report
  dir: ${dir}
  train_cost: ${train_cost}
  title: null
  write_to_dir: true
  tensorboard: ${tensorboard}
