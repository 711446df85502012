"""MPI basics under mpiexec (the mpich wheel from PyPI, or the cluster's MPI):
mpi4py works, a failure on one rank ends the job, one rank under mpiexec runs."""
import os
import shutil
import subprocess
import sys

import pytest

BIN = os.path.dirname(sys.executable)
MPIEXEC = shutil.which("mpiexec", path=BIN + os.pathsep + os.environ.get("PATH", ""))
pytestmark = pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec: pip install mpich")


def mpirun(n, *args, cwd=None):
    return subprocess.run([MPIEXEC, "-n", str(n), sys.executable, *args], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


def test_two_ranks_talk():
    code = ("from mpi4py import MPI; c = MPI.COMM_WORLD; "
            "total = c.allreduce(c.Get_rank() + 1); ranks = c.gather(c.Get_rank()); "
            "c.Get_rank() == 0 and print(c.Get_size(), total, ranks)")
    result = mpirun(2, "-c", code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "2 3 [0, 1]"


FAILING_RANK = """
import sys
from decomposition import world
comm, size, rank = world()
import pdem.simulation as simulation
if rank == 1:
    original = simulation.Simulation.step
    def failing(self, *args, **kwargs):
        if self.step_count == 5:
            raise RuntimeError("injected failure on rank 1")
        return original(self, *args, **kwargs)
    simulation.Simulation.step = failing
from pdem.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_an_exception_on_one_rank_ends_the_whole_job(tmp_path):
    """Rank 0 waits in a reduction while rank 1 fails: the job must end, not hang."""
    result = mpirun(2, "-c", FAILING_RANK, "run", "--steps", "50", cwd=tmp_path)
    assert result.returncode != 0
    assert "injected failure on rank 1" in result.stderr
    assert "pdem: rank 1 failed" in result.stderr
    assert not (tmp_path / "pdem_results.h5").exists()


def test_one_rank_under_mpiexec_runs(tmp_path):
    result = mpirun(1, "-m", "pdem.cli", "run", "--steps", "50", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "pdem_results.h5").exists()
