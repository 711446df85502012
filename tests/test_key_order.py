"""Rows joined in id order one part at a time (decomposition.key_order, and the serial
domain's stream_in_key_order; the two-rank form runs in tests/mpi_worker.py
snapshot_rows_in_id_order): every row once, in key order, in parts of at most part_rows
rows however the ids are spread."""
import numpy as np
from hypothesis import given, settings, strategies as st

from decomposition.key_order import key_edges, key_parts
from decomposition.serial import SerialDomain
from pdem.ids import ID_LIMIT


def _streamed(keys, arrays, part_rows):
    parts, prepared = [], []
    SerialDomain().stream_in_key_order(keys, arrays, lambda first, got: parts.append((first, got)),
                                       lambda shapes, dtypes: prepared.append((shapes, dtypes)), part_rows)
    return parts, prepared


def test_dense_ids_come_in_parts_of_at_most_part_rows_in_id_order():
    rng = np.random.default_rng(3)
    n = 1000
    keys = rng.permutation(n).astype(np.int64)
    x = rng.uniform(size=(n, 3))
    parts, prepared = _streamed(keys, (keys, x), 64)
    assert prepared == [([(n,), (n, 3)], [np.dtype(np.int64), np.dtype(np.float64)])]
    assert len(parts) == -(-n // 64)
    assert all(len(got[0]) <= 64 for _, got in parts)
    firsts = [first for first, _ in parts]
    assert firsts == list(np.cumsum([0] + [len(got[0]) for _, got in parts])[:-1])
    joined_keys = np.concatenate([got[0] for _, got in parts])
    assert np.array_equal(joined_keys, np.arange(n))
    assert np.array_equal(np.concatenate([got[1] for _, got in parts]), x[np.argsort(keys)])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(0, ID_LIMIT - 1), min_size=0, max_size=300, unique=True), st.integers(1, 50))
def test_any_unique_ids_come_whole_and_in_order(ids, part_rows):
    """Sparse or clumped ids (a particle file's): every row once, in id order, the
    parts' first rows consecutive, none over part_rows, and no more parts than
    2 N / part_rows + 1 (neighbours that fit in one are joined)."""
    keys = np.array(ids, dtype=np.int64)
    values = keys * 2.0 + 1.0
    parts, _ = _streamed(keys, (values,), part_rows)
    got = np.concatenate([g[0] for _, g in parts]) if parts else np.zeros(0)
    assert np.array_equal(got, np.sort(keys) * 2.0 + 1.0)
    assert [first for first, _ in parts] == list(np.cumsum([0] + [len(g[0]) for _, g in parts])[:-1])
    sizes = [len(g[0]) for _, g in parts]
    assert max(sizes, default=0) <= part_rows, sizes
    assert len(parts) <= 2 * len(keys) / part_rows + 1, sizes


def test_clumped_ids_are_cut_into_parts_of_at_most_part_rows():
    """Two files' ids merged, clumps at the two ends of the id range with a few strays
    between: equal widths alone put each clump in one part (the root then holds half
    the snapshot); the crowded ranges are cut again until every part fits."""
    clumps = np.concatenate([np.arange(50_000), ID_LIMIT - 1 - np.arange(30_000), [ID_LIMIT // 3, ID_LIMIT // 2]])
    keys = np.random.default_rng(2).permutation(clumps).astype(np.int64)
    equal = np.diff(np.searchsorted(np.sort(keys), key_edges(keys.min(), keys.max(), len(keys), 1000)))
    assert equal.max() >= 30_000                     # what the equal widths alone would do
    order, edges, bounds = key_parts(keys, keys.min(), keys.max(), len(keys), 1000)
    sizes = np.diff(bounds)
    assert sizes.max() <= 1000 and sizes.sum() == len(keys)
    assert np.all(np.diff(keys[order]) > 0) and np.all(np.diff(edges) > 0)
    assert len(sizes) <= 2 * len(keys) / 1000 + 1
    assert edges[0] == keys.min() and edges[-1] == keys.max() + 1


def test_edges_cover_the_key_range_without_overflow():
    top = np.iinfo(np.int64).max - 1
    edges = key_edges(top - 10 ** 6, top - 1, 10 ** 6, 1000)
    assert edges[0] == top - 10 ** 6 and edges[-1] == top and np.all(np.diff(edges) > 0)
    keys = np.array([5, 7, 9, 1000], dtype=np.int64)
    order, edges, bounds = key_parts(keys, 5, 1000, 4, 2)
    assert bounds[0] == 0 and bounds[-1] == 4 and np.array_equal(keys[order], np.sort(keys))
    assert np.diff(bounds).max() <= 2
    top_keys = top - 1 - np.arange(0, 3000, 3, dtype=np.int64)
    _, edges, bounds = key_parts(top_keys, top_keys.min(), top_keys.max(), 1000, 100)
    assert edges[-1] == top and np.diff(bounds).max() <= 100 and bounds[-1] == 1000


def test_a_snapshot_that_fails_half_way_leaves_none_behind(tmp_path, monkeypatch):
    """A full disk while the second part of a snapshot is written: the error reaches the
    caller, the half-written snapshot is removed, the one before it stays whole; a
    snapshot written in parts equals its rows sorted by id."""
    import h5py
    from pdem import output
    rng = np.random.default_rng(5)
    keys = rng.permutation(100).astype(np.int64)
    fields = {"id": keys, "x": rng.uniform(size=(100, 3))}
    writer = output.ResultsWriter(str(tmp_path / "r.h5"), "", "test", 1)
    output.write_snapshot_in_id_order(SerialDomain(), writer, 0, 0.0, fields, part_rows=30)
    consume, parts = output.SnapshotRows.consume, []

    def disk_fills(self, first, arrays):
        if len(parts) == 1:
            raise OSError("No space left on device")
        parts.append(first)
        consume(self, first, arrays)
    monkeypatch.setattr(output.SnapshotRows, "consume", disk_fills)
    try:
        output.write_snapshot_in_id_order(SerialDomain(), writer, 10, 1.0, fields, part_rows=30)
    except OSError:
        pass
    else:
        raise AssertionError("the full disk went unnoticed")
    assert parts == [0]
    writer.close(success=False)
    with h5py.File(tmp_path / "r.h5.partial", "r") as f:
        assert sorted(f["snapshots"]) == ["0"]
        assert np.array_equal(f["snapshots/0/id"][()], np.arange(100))
        assert np.array_equal(f["snapshots/0/x"][()], fields["x"][np.argsort(keys)])
