"""Rows of every rank joined in the order of their keys (particle ids), one part of the
key range at a time: what a snapshot in id order needs without one rank holding all
rows. Plain numpy; the domains do the messages."""
import numpy as np

PART_ROWS = 1 << 16      # rows a part holds at most (as pdem.particles.CHUNK_ROWS)


def key_edges(lowest, highest, total, part_rows=PART_ROWS):
    """Edges of ceil(total / part_rows) key ranges of equal width over [lowest, highest]
    (int64; the last edge is highest + 1): about part_rows rows in each where the keys
    are dense (ids 0..N-1, a packing's or a LAMMPS file's)."""
    parts = max(1, -(-int(total) // int(part_rows)))
    span = int(highest) - int(lowest) + 1
    # Python integers: span * p overflows int64 for ids near the top of their range
    return np.array([int(lowest) + span * p // parts for p in range(parts + 1)], dtype=np.int64)


def key_parts(keys, lowest, highest, total, part_rows=PART_ROWS, summed=None):
    """Key ranges that hold at most part_rows rows each over all ranks, and this rank's
    keys sorted into them: returns (order, edges, bounds): the stable order that sorts
    `keys`, the ranges' edges, and where each range starts in that order.

    Equal widths (key_edges) first, right for dense ids. Sparse or clumped ids (a file
    merged from two, ids left by deletions) can put all rows in one of them, so every
    range that holds more is cut again into equal widths until none does (unique keys:
    a range of one key holds one row; each cut at least halves the width, so at most 64
    rounds), and then neighbouring ranges are joined while together they hold at most
    part_rows, which leaves at most 2 total / part_rows + 1. summed(counts): a range's
    rows summed over the ranks (one collective a round, the same rounds on every rank,
    so every rank gets the same edges); None: this rank's keys are all."""
    keys = np.asarray(keys, dtype=np.int64)
    order = np.argsort(keys, kind="stable")
    in_order = keys[order]
    summed = summed or (lambda counts: counts)
    edges = key_edges(lowest, highest, total, part_rows)
    while True:
        counts = summed(np.diff(np.searchsorted(in_order, edges)).astype(np.int64))
        widths = np.diff(edges)
        crowded = np.nonzero((counts > part_rows) & (widths > 1))[0]
        if not len(crowded):
            break
        cuts = [edges]
        for k in crowded:
            pieces = int(min(widths[k], max(2, -(-int(counts[k]) // int(part_rows)))))
            start, width = int(edges[k]), int(widths[k])
            cuts.append(np.array([start + width * p // pieces for p in range(1, pieces)], dtype=np.int64))
        edges = np.unique(np.concatenate(cuts))
    kept, held = [0], 0
    for k, count in enumerate(counts):          # join neighbours while they fit in a part
        if held + count > part_rows and held:
            kept.append(k)
            held = 0
        held += count
    kept.append(len(counts))
    edges = edges[kept]
    return order, edges, np.searchsorted(in_order, edges)
