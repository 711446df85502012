#!/bin/bash
# Run one pdem scene with srun. Submit: sbatch jobs/slurm/run_scene_srun.sh jobs/scenes/sheared_box.toml
#SBATCH --job-name=pdem
#SBATCH --nodes=1
#SBATCH --ntasks=16                 # ranks = slabs; `pdem info SCENE --json` gives max_ranks
#SBATCH --cpus-per-task=1
#SBATCH --time=02:00:00
#SBATCH --output=pdem-%j.log
set -euo pipefail
SCENE=${1:?usage: sbatch run_scene_srun.sh SCENE [pdem run options]}
shift
# the site's MPI; mpi4py built against it: python -m pip install --no-binary mpi4py mpi4py
module load python openmpi 2>/dev/null || true
source "${PDEM_VENV:-$HOME/pdem-venv}/bin/activate"
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
pdem validate "$SCENE" "$@"                       # refuse a bad scene before asking for ranks
srun --mpi=pmix -n "$SLURM_NTASKS" pdem run "$SCENE" --out "pdem-${SLURM_JOB_ID}.h5" "$@"
