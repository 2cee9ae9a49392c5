#!/bin/bash
#SBATCH --job-name={{job_name}}
#SBATCH --array={{array}}
#SBATCH --cpus-per-task={{cpus_per_task}}
#SBATCH --time={{time}}
#SBATCH --output={{log_dir}}/slurm-%A_%a.out
#SBATCH --requeue
#SBATCH --signal=B:TERM@120
{{extra_sbatch}}
# Rendered by `benchmark.sh --slurm` from benchmark/slurm_template.sbatch: one array task per run
# (algorithm, env, seed); {{n_runs}} runs, at most {{concurrency}} at a time. Each task appends to its own log.
# Preemption or the time limit: SLURM sends SIGTERM (120 s before the limit, --signal), the run writes a checkpoint
# and exits 75, and the task requeues itself; the requeued task resumes from the checkpoint.
set -uo pipefail
cd {{workdir}}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
COMMANDS=(
{{commands}}
)
echo "array task ${SLURM_ARRAY_TASK_ID} on $(hostname): ${COMMANDS[$SLURM_ARRAY_TASK_ID]}"
eval "exec ${COMMANDS[$SLURM_ARRAY_TASK_ID]}" &  # exec: the signal reaches the run itself
child=$!
trap 'kill -TERM "$child" 2>/dev/null' TERM
wait "$child"; rc=$?
if [ "$rc" -gt 128 ]; then wait "$child"; rc=$?; fi  # the trap interrupted the first wait
if [ "$rc" -eq 75 ]; then
  echo "interrupted after a checkpoint: requeueing"
  scontrol requeue "${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"
fi
exit "$rc"
