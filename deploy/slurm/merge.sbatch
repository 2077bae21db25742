#!/bin/bash
# Merge the shards of deploy/slurm/sweep.sbatch once they are all done:
#   sbatch --dependency=afterok:<array job id> deploy/slurm/merge.sbatch
#SBATCH --job-name=swarm-merge
#SBATCH --time=00:10:00
#SBATCH --output=runs/cluster/slurm-merge-%j.out
set -euo pipefail
OUT=${SWARM_OUT:-runs/cluster}
SWARM=${SWARM:-target/release/swarm}
# Exit 2, naming them, if a shard or a run is missing or duplicated, or the shards ran
# different sweeps or programs.
exec "$SWARM" sweep merge "$OUT"/shard-* --out "$OUT/merged"
