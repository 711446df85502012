"""Everything MPI lives here. Physics and the step loop see a `domain` object:
rank, size, ownership, ghosts, migration, reductions. The serial stand-in runs
without mpiexec; MPI is initialised only when a launcher started the process."""
import math
import os

from .serial import SerialDomain

# Launchers set one of these; without them we never initialise MPI (fast, no mpiexec needed).
_LAUNCHER_VARIABLES = ("PMI_RANK", "PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MPI_LOCALNRANKS",
                       "PMIX_RANK", "HYDRA_CONTROL_FD")


class UnsupportedRankCount(Exception):
    def __init__(self, message, rank):
        super().__init__(message)
        self.rank = rank


def world():
    """(communicator or None, size, rank) of this process."""
    if not any(v in os.environ for v in _LAUNCHER_VARIABLES):
        return None, 1, 0
    from mpi4py import MPI
    comm = MPI.COMM_WORLD
    return comm, comm.Get_size(), comm.Get_rank()


def on_root(read, comm=None, shared=None):
    """read() on the root of `comm` only (on this process without one), its result
    broadcast to every rank (through `shared(result)`: what the others need of it), and
    an error it raises raised on every rank alike: a file is read once, and every rank
    stops with the same message or goes on with the same values."""
    if comm is None or comm.Get_size() == 1:
        return read()
    if comm.Get_rank() == 0:
        try:
            result = read()
        except Exception as err:
            from pdem.errors import InputFileError
            # these pickle as themselves; anything else is a bug, reported where it happened
            sent = err if isinstance(err, (InputFileError, ArithmeticError, ValueError)) else \
                RuntimeError(f"rank 0 failed reading: {type(err).__name__}: {err}")
            comm.bcast((False, sent), root=0)
            raise
        comm.bcast((True, shared(result) if shared is not None else result), root=0)
        return result
    ok, value = comm.bcast(None, root=0)
    if not ok:
        raise value
    return value


def abort_job(code):
    """End every rank of the job now (a failure seen by one rank only)."""
    comm, size, _ = world()
    if size > 1:
        import sys
        import time
        sys.stdout.flush()
        sys.stderr.flush()
        time.sleep(0.5)      # let the launcher forward this rank's last line before the job is torn down
        comm.Abort(code)
    raise SystemExit(code)


def max_ranks(length, halo):
    """Slabs must be at least a halo thick."""
    return max(1, int(math.floor(length / halo * (1 + 1e-12))))


def make_domain(scene, comm=None):
    """The domain for this process: serial on one rank, slabs on several. comm: a
    sub-communicator to run on (a sweep packs points on parts of the job), default all
    ranks of the launcher."""
    from pdem.box import Box
    d = scene.derived
    box = Box(d.box, scene.box.boundary, d.shear_rate, d.wall_velocity)
    if comm is None:
        comm, size, rank = world()
    else:
        size, rank = comm.Get_size(), comm.Get_rank()
    if size == 1:
        return SerialDomain(box)
    dec = scene.decomposition
    axis = "xyz".index(dec.axis)
    allowed = max_ranks(d.box[axis], d.halo_width)
    if size > allowed:
        raise UnsupportedRankCount(
            f"decomposition.axis = {dec.axis!r}: {size} slabs of {d.box[axis] / size:.4g} m are thinner than the "
            f"halo ({d.halo_width:.4g} m); this scene runs on at most {allowed} ranks", rank)
    from .slab import SlabDomain
    return SlabDomain(comm, box, dec.axis, d.halo_width, dec.balance_interval, dec.balance_weight,
                      contact_halo=d.contact_halo_width, ghost_transport=dec.ghost_transport)
