"""Sub-communicators: a sweep packs several points on the ranks of one job."""


def size_and_rank(comm=None):
    """(size, rank) of `comm`, or of the whole job (1, 0 without a launcher)."""
    if comm is None:
        from . import world
        _, size, rank = world()
        return size, rank
    return comm.Get_size(), comm.Get_rank()


class Groups:
    """Consecutive blocks of `ranks_per_group` ranks of `comm`, each with its own
    communicator (`group`, None for ranks left over when the size is not a multiple).
    `index`: this rank's block, `count`: the number of blocks."""

    def __init__(self, comm, ranks_per_group):
        size, rank = comm.Get_size(), comm.Get_rank()
        self.count = size // ranks_per_group
        if self.count == 0:
            raise ValueError(f"the job has {size} ranks; a point needs {ranks_per_group}")
        self.world = comm
        self.is_world_root = rank == 0
        index = rank // ranks_per_group
        self.index = index if index < self.count else None
        color = index if self.index is not None else self.count       # every rank takes part in the split
        group = comm.Split(color=color, key=rank)
        self.group = group if self.index is not None else None
        self.size = group.Get_size()
        self.is_group_root = self.index is not None and group.Get_rank() == 0

    def barrier(self):
        self.world.Barrier()

    def gather(self, value):
        """Every rank's value, on the job's root (None elsewhere)."""
        return self.world.gather(value, root=0)
