# SLURM through hydra-submitit-launcher 1.2.0 (the PyPI release; it has no `srun_args` or `python` fields).
#   python train.py -m +sweep=multi_seed hydra/launcher=slurm hydra.launcher.partition=gpu
# Each sweep point is one SLURM array task. submitit runs the job itself with `srun`, one task per
# `tasks_per_node`, so tasks_per_node = gpus_per_node = trainer.devices and nodes = trainer.num_nodes:
# Lightning's SLURMEnvironment then takes each process's rank from SLURM_PROCID/SLURM_LOCALID.
# On a CPU-only partition set hydra.launcher.gpus_per_node=null (sbatch rejects GPUs a node lacks).
# A preempted (`scontrol requeue`) or timed-out job re-runs the same Hydra job in the same run
# directory, and training auto-resumes from <run dir>/checkpoints/last.ckpt (training/resume.py);
# submitit preempts with its own USR2 handler, so Lightning writes no HPC checkpoint: keep
# callbacks.model_checkpoint.every_n_train_steps small enough to lose little.
defaults:
  - submitit_slurm

partition: ${oc.env:ANCHORALIGN_SLURM_PARTITION,null}
timeout_min: 240
nodes: ${trainer.num_nodes}
tasks_per_node: ${trainer.devices}
gpus_per_node: ${trainer.devices}
cpus_per_task: 8
mem_gb: 64
# The preemption signal (USR2 in submitit 1.5) this long before the time limit; submitit then
# requeues the task, up to max_num_timeout times.
signal_delay_s: 120
max_num_timeout: 3
array_parallelism: 64
# Lines run in the sbatch script before srun. submitit already calls this venv's python by its
# absolute path; activating it also puts its tools on PATH for anything the job shells out to.
setup:
  - source ${oc.env:VIRTUAL_ENV,${hydra.runtime.cwd}/.venv}/bin/activate
  - export PYTHONUNBUFFERED=1
  - export MUJOCO_GL=${oc.env:MUJOCO_GL,egl} PYOPENGL_PLATFORM=${oc.env:PYOPENGL_PLATFORM,egl}
