#!/bin/bash
# Multi-node Lightning DDP for one training run (no Hydra multirun): one SLURM task per GPU,
# started by srun, so Lightning's SLURMEnvironment reads each rank from SLURM_PROCID/SLURM_LOCALID.
#
#   sbatch slurm/multinode_ddp.sbatch                                  # 2 nodes x 4 GPUs
#   sbatch --nodes=4 slurm/multinode_ddp.sbatch +experiment=anchor_align   # extra args go to train.py
#
# Keep three numbers equal: --nodes = trainer.num_nodes, --ntasks-per-node = --gpus-per-node =
# trainer.devices (this script passes SLURM's own values to train.py, so editing the #SBATCH lines or
# `sbatch --nodes=...` is enough). Fewer tasks than devices makes Lightning wait for ranks that never come.
#
#SBATCH --job-name=anchoralign-ddp
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=8
#SBATCH --mem=0
#SBATCH --time=24:00:00
#SBATCH --output=slurm-%x-%j.out
# Lightning's auto-requeue: 90 s before the time limit SLURM sends USR1; Lightning saves an HPC
# checkpoint (hpc_ckpt_N.ckpt in the run dir), runs `scontrol requeue`, and loads it on restart.
#SBATCH --signal=SIGUSR1@90
#SBATCH --requeue
#SBATCH --open-mode=append
set -euo pipefail

REPO=${ANCHORALIGN_REPO:-${SLURM_SUBMIT_DIR:-$PWD}}
cd "$REPO"
# shellcheck disable=SC1091
source "${ANCHORALIGN_VENV:-$REPO/.venv}/bin/activate"
export PYTHONUNBUFFERED=1
export MUJOCO_GL=${MUJOCO_GL:-egl} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-egl}
# One fixed run directory per SLURM job: a requeued job (same SLURM_JOB_ID) lands in the same
# directory and auto-resumes from its checkpoints/last.ckpt (or Lightning's HPC checkpoint).
RUN_DIR=${ANCHORALIGN_RUN_DIR:-$REPO/logs/train/slurm/${SLURM_JOB_NAME}-${SLURM_JOB_ID}}
# Test knobs (tests/test_slurm.py runs this on CPUs): the entry point and the trainer preset.
SCRIPT=${ANCHORALIGN_TRAIN_SCRIPT:-train.py}
TRAINER=${ANCHORALIGN_TRAINER:-ddp}

NODES=${SLURM_JOB_NUM_NODES:?run this with sbatch}
TASKS_PER_NODE=${SLURM_NTASKS_PER_NODE:?set --ntasks-per-node}
echo "$(date -Is) job $SLURM_JOB_ID restart ${SLURM_RESTART_COUNT:-0}: $NODES node(s) x $TASKS_PER_NODE task(s) -> $RUN_DIR"

# srun starts every rank; without it Lightning would spawn local workers and hang waiting for the
# other nodes. Each rank composes the same config; only rank 0 writes .hydra/ (the others get
# hydra.output_subdir=null, as Lightning does for the workers it spawns itself).
srun --kill-on-bad-exit=1 bash -c '
  extra=(); [[ $SLURM_PROCID == 0 ]] || extra=(hydra.output_subdir=null)
  exec python "$0" "$@" "${extra[@]}"
' "$SCRIPT" \
  trainer="$TRAINER" \
  trainer.num_nodes="$NODES" \
  trainer.devices="$TASKS_PER_NODE" \
  hydra.run.dir="$RUN_DIR" \
  "$@"
