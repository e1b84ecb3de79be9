#!/usr/bin/env bash
# The leave-one-out grid as a W&B sweep: creates the sweep, submits one agent per grid point as a SLURM
# job array (sweeps/agents.sbatch), and a job that rebuilds the Rank/Δ table when all of them have ended.
#   bash sweeps/wandb_sweep.sh ENTITY [sbatch options for the agents, e.g. --partition=gpu --account=mylab]
# Run it from anywhere; runs land in <repository>/outputs/wandb_sweeps/<sweep id>/<variant>/<seed>/.
set -euo pipefail
entity="${1:?usage: bash sweeps/wandb_sweep.sh ENTITY [sbatch options]}"
shift
cd "$(dirname "$0")/.."
out=$(wandb sweep --entity "$entity" --project kbr sweeps/leave_one_out.yaml 2>&1) || { printf '%s\n' "$out" >&2; exit 1; }
id=$(printf '%s\n' "$out" | sed -n 's/.*sweep with ID: *\([A-Za-z0-9]*\).*/\1/p' | tail -n 1)
[ -n "$id" ] || { printf 'wandb sweep printed no sweep id:\n%s\n' "$out" >&2; exit 1; }
mkdir -p "outputs/wandb_sweeps/$id"
job=$(sbatch --parsable "$@" sweeps/agents.sbatch "$entity/kbr/$id")
echo "W&B sweep $entity/kbr/$id: agents in SLURM job array $job"
kbr-aggregate "outputs/wandb_sweeps/$id" --slurm-after "$job" --with-published
