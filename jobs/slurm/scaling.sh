#!/bin/bash
# Strong and weak scaling of the sheared box up to the allocation's task count.
# Submit: sbatch --ntasks=64 jobs/slurm/scaling.sh   (prints one JSON object to the log)
#SBATCH --job-name=pdem-scaling
#SBATCH --nodes=1
#SBATCH --ntasks=64
#SBATCH --cpus-per-task=1
#SBATCH --time=01:00:00
#SBATCH --output=pdem-scaling-%j.json
set -euo pipefail
module load python openmpi 2>/dev/null || true
source "${PDEM_VENV:-$HOME/pdem-venv}/bin/activate"
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
export PDEM_MPIEXEC="srun --mpi=pmix"           # how scaling.py starts K ranks ("mpirun" works too)
RANKS=1; k=2; while [ "$k" -le "$SLURM_NTASKS" ]; do RANKS="$RANKS,$k"; k=$((k * 2)); done
python jobs/bench/scaling.py --n "${N:-400000}" --ranks "$RANKS" --weak --steps 1000
