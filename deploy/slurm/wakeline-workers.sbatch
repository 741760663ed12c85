#!/bin/bash
# Training workers on a Slurm cluster: one worker per task, one job per CPU of the task. The
# coordinator (`wakeline-trainer weights|table1|baselines|seqlen --pool "$POOL" ...`, or
# `./run-experiments paper --pool "$POOL"`) runs anywhere that reaches the lab
# router; the workers end with the allocation (their running jobs are then sent elsewhere).
#
#   sbatch --export=ALL,POOL=paper deploy/slurm/wakeline-workers.sbatch
#
# Needs wakeline-trainer on every node (WAKELINE_TRAINER), and the `worker` identity's config
# and TLS files from deploy/tls/make-lab readable there (WAKELINE_CONFIG).
#SBATCH --job-name=wakeline-workers
#SBATCH --ntasks=16
#SBATCH --cpus-per-task=4
#SBATCH --time=24:00:00
#SBATCH --output=wakeline-workers-%j.log
set -euo pipefail
: "${POOL:?set POOL to the farm's name}"
TRAINER=${WAKELINE_TRAINER:-wakeline-trainer}
CONFIG=${WAKELINE_CONFIG:-/etc/wakeline/clients/worker.json5}
export RUST_LOG=${RUST_LOG:-info,zenoh=warn}
# Each task names itself by the allocation and its rank, so names never collide.
srun --kill-on-bad-exit=0 bash -c \
  'exec "$0" worker --pool "$1" --node "slurm-${SLURM_JOB_ID}-${SLURM_PROCID}" --jobs "${SLURM_CPUS_PER_TASK:-1}" --config "$2"' \
  "$TRAINER" "$POOL" "$CONFIG"
