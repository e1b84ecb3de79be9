#!/bin/bash
# One kbr training run on one GPU of a SLURM cluster, inside the Apptainer image (docker/README.md).
#
#   sbatch docker/kbr.sbatch +experiment=ablate_araug preset=paper seed=42
#   KBR_SIF=/shared/kbr.sif KBR_DATA=/scratch/data sbatch docker/kbr.sbatch +experiment=kbr preset=paper
#
# Arguments are Hydra overrides for train.py (none: the paper's full model). sbatch passes the
# submitting shell's environment on (WANDB_API_KEY, the KBR_* folders below). The run folder is
# $KBR_RUNS/sbatch/<job name>-<hash of the overrides>: the same command resumes the same run.
#SBATCH --job-name=kbr
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=1
#SBATCH --cpus-per-task=8
#SBATCH --mem=64G
#SBATCH --time=3-00:00:00
#SBATCH --output=%x-%j.out
#SBATCH --open-mode=append
#SBATCH --requeue
# The warning 300 s before the time limit (and on preemption) goes to the training process: it saves
# last.ckpt after the current step, requeues the job (`slurm_requeue=scontrol` below) and exits; the
# requeued job resumes in the same run folder. A job requeued or preempted without the warning resumes
# from the newest periodic last.ckpt.
#SBATCH --signal=USR2@300
# Site-specific: #SBATCH --partition=... / --account=... (older SLURM: --gres=gpu:1 for the GPU)
set -euo pipefail

SIF=${KBR_SIF:-$HOME/kbr.sif}                 # apptainer build kbr.sif docker-daemon://kbr:latest
DATA=${KBR_DATA:-/data}                       # datasets (written to once: targets/, synthetic renders)
RUNS=${KBR_RUNS:-/runs}                       # runs, results, checkpoints, offline W&B
CACHE=${KBR_CACHE:-$HOME/.cache/kbr}          # pretrained weights (fill it on a login node: README)
mkdir -p "$RUNS" "$CACHE"

# Compute nodes without internet: W&B logs offline (`wandb sync` later) and the Hugging Face hub is
# not contacted (weights come from $CACHE). Submit with WANDB_MODE=online HF_HUB_OFFLINE=0 where
# the nodes can reach the internet.
export WANDB_MODE=${WANDB_MODE:-offline}
export HF_HUB_OFFLINE=${HF_HUB_OFFLINE:-1}

if [ "$#" -eq 0 ]; then
    set -- +experiment=kbr preset=paper
fi

# A run folder named by the overrides, not by the time: a requeued or resubmitted job with the same
# overrides finds its last.ckpt and resumes. KBR_RUN_NAME names it yourself.
tag=$(printf '%s\n' "$@" | sha1sum | cut -c1-10)
run="sbatch/${KBR_RUN_NAME:-${SLURM_JOB_NAME:-kbr}-$tag}"
set -- "$@" slurm_requeue=scontrol

# srun is given the CPU count explicitly: some SLURM releases do not pass --cpus-per-task on to steps.
if [ -n "${KBR_PYTHON:-}" ]; then
    # No container: a Python environment where kbr is installed (KBR_PYTHON=/path/to/venv/bin/python).
    exec srun --cpus-per-task="${SLURM_CPUS_PER_TASK:-8}" "$KBR_PYTHON" -m kbr.cli.train "$@" \
        "hydra.run.dir=$RUNS/$run"
fi
exec srun --cpus-per-task="${SLURM_CPUS_PER_TASK:-8}" apptainer run --nv \
    --bind "$DATA:/data,$RUNS:/runs,$CACHE:/cache" \
    "$SIF" "$@" "hydra.run.dir=/runs/$run"
