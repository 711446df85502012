#!/bin/bash
# A run longer than the queue's time limit: checkpoint when SLURM warns, requeue, resume.
#   sbatch jobs/slurm/run_resubmitting.sh SCENE RESULTS.h5 [pdem run options]
# SLURM sends SIGUSR1 to every task 300 s before the limit (--signal=USR1@300, no B:
# so srun's tasks get it); pdem writes one checkpoint at the next step on all ranks and
# exits with status 75; this script then requeues the job, which resumes from the
# newest <RESULTS.h5>.ckpt-<step>.h5. Set [checkpoint] interval or wall_interval in the
# scene as well, so that a failed node costs at most that much.
#SBATCH --job-name=pdem
#SBATCH --nodes=1
#SBATCH --ntasks=16                 # ranks = slabs; `pdem info SCENE --json` gives max_ranks
#SBATCH --cpus-per-task=1
#SBATCH --time=24:00:00
#SBATCH --signal=USR1@300
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=pdem-%j.log
set -uo pipefail
SCENE=${1:?usage: sbatch run_resubmitting.sh SCENE RESULTS.h5 [pdem run options]}
RESULTS=${2:?usage: sbatch run_resubmitting.sh SCENE RESULTS.h5 [pdem run options]}
shift 2
module load python openmpi 2>/dev/null || true
source "${PDEM_VENV:-$HOME/pdem-venv}/bin/activate"
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1

# the newest checkpoint of this run, if any (names end in .ckpt-<step>.h5)
newest=$(ls "$RESULTS".ckpt-*.h5 2>/dev/null | sed 's/.*\.ckpt-\([0-9]*\)\.h5$/\1 &/' | sort -n | tail -1 | cut -d' ' -f2-)
if [ -n "$newest" ]; then
    echo "resuming from $newest (restart ${SLURM_RESTART_COUNT:-0})"
    srun --mpi=pmix -n "$SLURM_NTASKS" pdem run --resume "$newest" --out "$RESULTS" "$@"
else
    pdem validate "$SCENE" "$@" || exit $?          # refuse a bad scene before asking for ranks
    srun --mpi=pmix -n "$SLURM_NTASKS" pdem run "$SCENE" --out "$RESULTS" "$@"
fi
status=$?
if [ "$status" -eq 75 ]; then                     # checkpointed on the signal: go on in a new allocation
    scontrol requeue "$SLURM_JOB_ID"
    exit 0
fi
exit "$status"
