#!/usr/bin/env bash
# Sweep algorithms x environments x seeds, locally or as a SLURM job array; see `./benchmark.sh --help`.
#   ./benchmark.sh --algos dosac sac td3 --env-ids Ant-v4 Walker2d-v4 --seeds 1 2 3 --workers 2 -- --total-timesteps 200000
exec "${PYTHON:-python}" "$(dirname "$0")/benchmark/sweep.py" "$@"
