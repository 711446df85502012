"""Sub-communicators: a sweep packs several points on the ranks of one job."""


def split_groups(comm, ranks_per_group):
    """(group communicator, group index, number of groups) for this rank: consecutive
    blocks of `ranks_per_group` ranks; ranks left over (size not a multiple) get
    (None, None, n_groups) and take no points."""
    size, rank = comm.Get_size(), comm.Get_rank()
    n_groups = size // ranks_per_group
    if n_groups == 0:
        raise ValueError(f"the job has {size} ranks; a point needs {ranks_per_group}")
    group = rank // ranks_per_group
    if group >= n_groups:
        comm.Split(color=n_groups, key=rank)          # the collective call every rank makes
        return None, None, n_groups
    return comm.Split(color=group, key=rank), group, n_groups
