#!/bin/bash
#SBATCH --job-name={{job_name}}
#SBATCH --array={{array}}
#SBATCH --cpus-per-task={{cpus_per_task}}
#SBATCH --time={{time}}
#SBATCH --output={{log_dir}}/slurm-%A_%a.out
{{extra_sbatch}}
# Rendered by `benchmark.sh --slurm` from benchmark/slurm_template.sbatch: one array task per run
# (algorithm, env, seed); {{n_runs}} runs, at most {{concurrency}} at a time. Each task writes its own log file.
set -euo pipefail
cd {{workdir}}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
COMMANDS=(
{{commands}}
)
echo "array task ${SLURM_ARRAY_TASK_ID} on $(hostname): ${COMMANDS[$SLURM_ARRAY_TASK_ID]}"
eval "${COMMANDS[$SLURM_ARRAY_TASK_ID]}"
