#!/bin/bash
# Run one pdem scene with mpirun inside an allocation. Submit: sbatch jobs/slurm/run_scene_mpirun.sh SCENE
#SBATCH --job-name=pdem
#SBATCH --nodes=1
#SBATCH --ntasks=16
#SBATCH --cpus-per-task=1
#SBATCH --time=02:00:00
#SBATCH --output=pdem-%j.log
set -euo pipefail
SCENE=${1:?usage: sbatch run_scene_mpirun.sh SCENE [pdem run options]}
shift
module load python openmpi 2>/dev/null || true
source "${PDEM_VENV:-$HOME/pdem-venv}/bin/activate"
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
pdem validate "$SCENE" "$@"
# large runs: add --set decomposition.snapshots=per_rank (one file per rank, joined by a virtual dataset)
mpirun -n "$SLURM_NTASKS" pdem run "$SCENE" --out "pdem-${SLURM_JOB_ID}.h5" "$@"
