"""Rows of every rank joined in the order of their keys (particle ids), one part of the
key range at a time: what a snapshot in id order needs without one rank holding all
rows. Plain numpy; the domains do the messages."""
import numpy as np

PART_ROWS = 1 << 16      # rows a part holds when the keys are dense (as pdem.particles.CHUNK_ROWS)


def key_edges(lowest, highest, total, part_rows=PART_ROWS):
    """Edges of ceil(total / part_rows) key ranges of equal width over [lowest, highest]
    (int64; the last edge is highest + 1). Dense keys (ids 0..N-1, a packing's or a
    LAMMPS file's) put about part_rows rows in each; sparse ones may put more in a part,
    never more than all of them."""
    parts = max(1, -(-int(total) // int(part_rows)))
    span = int(highest) - int(lowest) + 1
    # Python integers: span * p overflows int64 for ids near the top of their range
    return np.array([int(lowest) + span * p // parts for p in range(parts + 1)], dtype=np.int64)


def sorted_bounds(keys, edges):
    """The order that sorts `keys` (stable) and, in it, where each key range starts."""
    order = np.argsort(keys, kind="stable")
    return order, np.searchsorted(keys[order], edges)
