#!/bin/bash
# One W&B agent per array task, each running exactly one run of the sweep (18 grid points).
# Submitted by sweeps/wandb_sweep.sh (which creates the sweep first); by hand, from the repository root:
#   sbatch sweeps/agents.sbatch ENTITY/kbr/SWEEP_ID
# %6: at most 6 runs at a time; edit to your share of the cluster. Resources as conf/hydra/launcher/slurm.yaml.
# The agents talk to the W&B server (they fetch their grid point from it): the nodes need internet.
# Without it use the Hydra launcher instead (same grid, same folders layout, same table):
#   python train.py +experiment=kbr,ablate_fwd_pose,ablate_rand_supp,ablate_learn_K,ablate_araug,ablate_all \
#       preset=paper seed=42,195,335 -m hydra/launcher=slurm
#SBATCH --job-name=kbr-agent
#SBATCH --array=0-17%6
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --gpus-per-node=1
#SBATCH --cpus-per-task=8
#SBATCH --mem=64G
#SBATCH --time=3-00:00:00
#SBATCH --output=outputs/wandb_sweeps/kbr-agent_%A_%a.out
set -euo pipefail

SWEEP_ID="${1:?usage: sbatch sweeps/agents.sbatch <entity>/<project>/<sweep_id>}"
cd "${SLURM_SUBMIT_DIR:-$(dirname "$0")/..}"     # the repository root: program is train.py
# Activate the environment kbr is installed in, e.g.:
#   source .venv/bin/activate        or        conda activate kbr
export KBR_DATA_DIR="${KBR_DATA_DIR:-$PWD/data}"

# --count 1: this task runs one grid point and exits; the array provides the 18 tasks.
exec wandb agent --count 1 "$SWEEP_ID"
