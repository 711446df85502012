"""Two-rank runs under mpiexec (the mpich wheel from PyPI, or the cluster's MPI).

Until the slab decomposition lands, a multi-rank start must end every rank at once
with one clear line and exit status 2, writing nothing; mpi4py itself must work."""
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


def test_two_rank_run_is_refused_cleanly(tmp_path):
    result = mpirun(2, "-m", "pdem.cli", "run", "--steps", "10", cwd=tmp_path)
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.startswith("pdem:")]
    assert lines == ["pdem: started on 2 ranks, but this pdem version runs on one rank only "
                     "(slab decomposition is not built yet); run without mpiexec or with -n 1"]
    assert "Traceback" not in result.stderr
    assert os.listdir(tmp_path) == []


def test_one_rank_under_mpiexec_runs(tmp_path):
    result = mpirun(1, "-m", "pdem.cli", "run", "--steps", "50", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "pdem_results.h5").exists()
