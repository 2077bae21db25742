#!/bin/bash
# One shard of a swarm sweep per array task; submit with
#   sbatch --array=0-15 deploy/slurm/sweep.sbatch
# and merge when every task is done (see README.md here):
#   sbatch --dependency=afterok:<job id> deploy/slurm/merge.sbatch
#SBATCH --job-name=swarm-sweep
#SBATCH --cpus-per-task=2
#SBATCH --time=02:00:00
#SBATCH --output=runs/cluster/slurm-%A_%a.out
set -euo pipefail

# Shared storage that every node and the merge job see.
OUT=${SWARM_OUT:-runs/cluster}
SWARM=${SWARM:-target/release/swarm}

# swarm reads SLURM_ARRAY_TASK_ID, SLURM_ARRAY_TASK_COUNT and SLURM_ARRAY_TASK_MIN itself:
# this task runs the sweep's runs whose index is (task id - min) modulo the task count.
# Resumable: a task that is requeued or resubmitted skips the runs it finished.
exec "$SWARM" sweep configs/case2.toml configs/case3.toml configs/case4.toml \
  --seeds 0..1000 \
  --grid comm.drop_probability=0,0.2,0.5,0.8 \
  --jobs "${SLURM_CPUS_PER_TASK:-2}" \
  --out "$OUT/shard-${SLURM_ARRAY_TASK_ID}"
