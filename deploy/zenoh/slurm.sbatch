#!/bin/bash
# A swarm run across the nodes of a Slurm allocation, over Zenoh: the world on the first node,
# one robot per task. Submit with as many tasks as the scenario has robots, plus one:
#   sbatch --ntasks=4 deploy/zenoh/slurm.sbatch configs/case4.toml
#SBATCH --job-name=swarm-zenoh
#SBATCH --cpus-per-task=1
#SBATCH --time=00:30:00
set -euo pipefail
SCENARIO=${1:?scenario file}
SWARM=${SWARM:-target/release/swarm}
WORLD_HOST=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
LISTEN=tcp/$(getent hosts "$WORLD_HOST" | awk '{print $1}'):${PORT:-7447}
KEY=${SLURM_JOB_ID}
srun --nodes=1 --ntasks=1 --nodelist="$WORLD_HOST" \
  "$SWARM" world "$SCENARIO" --transport zenoh --listen "$LISTEN" --key "$KEY" --out "runs/zenoh-$SLURM_JOB_ID" &
# Robots: the tasks of this second step are robots 0 .. NTASKS - 2 (SLURM_PROCID).
srun --ntasks=$((SLURM_NTASKS - 1)) bash -c \
  "exec $SWARM agent --id \$SLURM_PROCID --transport zenoh --connect $LISTEN --key $KEY"
wait
