"""Everything MPI lives here. Physics and the step loop see a `domain` object:
rank, size, and collective reductions; the serial stand-in runs without mpiexec."""
import os

from .serial import SerialDomain

# Launchers set one of these; without them we never initialise MPI (fast, no mpiexec needed).
_LAUNCHER_VARIABLES = ("PMI_RANK", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MPI_LOCALNRANKS",
                       "PMIX_RANK", "HYDRA_CONTROL_FD")


class UnsupportedRankCount(Exception):
    def __init__(self, message, rank):
        super().__init__(message)
        self.rank = rank


def launched_ranks():
    """Number of ranks this process was started with (1 without an MPI launcher)."""
    if not any(v in os.environ for v in _LAUNCHER_VARIABLES):
        return 1, 0
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    return comm.Get_size(), comm.Get_rank()


def make_domain():
    size, rank = launched_ranks()
    if size > 1:
        raise UnsupportedRankCount(
            f"started on {size} ranks, but this pdem version runs on one rank only "
            "(slab decomposition is not built yet); run without mpiexec or with -n 1", rank)
    return SerialDomain()
