# submitit's local executor: the same code path as hydra/launcher=slurm (pickled job, submitit's
# signal handlers, requeue by checkpoint()) without a cluster, for tests and one-machine sweeps.
#   python train.py -m +sweep=multi_seed hydra/launcher=local
defaults:
  - submitit_local

timeout_min: 120
nodes: 1
tasks_per_node: 1
gpus_per_node: null
cpus_per_task: null
