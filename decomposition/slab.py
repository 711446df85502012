"""Slab decomposition over MPI: ownership by coordinate along one axis, ghost
(halo) copies of the particles near the slab faces, migration of owners with all
they carry (contact springs included), load balancing, reductions, gathers.

Rank r owns the particles with bounds[r] <= coordinate < bounds[r+1]. Ghosts are
copies of the neighbours' particles within the halo of the faces, shifted by the
box length across the periodic ends, so locally the slab axis never wraps. The
ghost lists are fixed at each neighbour rebuild (like LAMMPS' borders); between
rebuilds only positions, velocities and spins of the ghosts travel.
"""
import weakref

import numpy as np
from mpi4py import MPI

from pdem.errors import RunError, SceneError
from pdem.ids import has_end_among, pair_key, split_pair_key
from pdem.jit import kernel
from pdem.models import Declared
from pdem.neighbours import Frame
from pdem.particles import ParticleState

from .key_order import PART_ROWS, key_parts

_GHOST_FIELDS = 9          # x, v, omega per ghost and step
_KEY_ORDER_TAG = 14        # the parts of stream_in_key_order (a snapshot in id order), in order
_STREAM_TAG = 15           # the arrays of stream_to_root (a checkpoint), in order
_SCATTER_TAG = 16          # the pieces of a start-state file the root parsed
_BLOCK_TAG = 1000          # first tag of packed_in_blocks' face layers (+ the face's index)
_GHOST_TAG = 17            # first point-to-point tag of the ghost update (three per direction: x, v, omega)


def _bounds(ranges):
    """(starts, stops) as two int64 arrays of a list of (start, stop)."""
    pairs = np.array(ranges, dtype=np.int64).reshape(-1, 2)
    return np.ascontiguousarray(pairs[:, 0]), np.ascontiguousarray(pairs[:, 1])


def _kept_then_arrived(rows, keep, arrived):
    """The rows flagged in `keep`, then the arrived pieces, in one new array (one copy;
    none when all stay and none arrive)."""
    count = int(np.count_nonzero(keep))
    if count == len(rows) and not arrived:
        return np.ascontiguousarray(rows)
    out = np.empty((count + sum(len(a) for a in arrived),) + rows.shape[1:], dtype=rows.dtype)
    np.compress(keep, rows, axis=0, out=out[:count])
    for piece in arrived:
        out[count:count + len(piece)] = piece
        count += len(piece)
    return out


def _kept_failure(failure, call, *args):
    """call(*args) (None: nothing to call) unless an earlier call failed; returns the
    first exception, kept rather than raised: the root of a stream goes on receiving,
    since the senders block until it has (a full disk fails one rank, not the job)."""
    if failure is None and call is not None:
        try:
            call(*args)
        except Exception as error:
            return error
    return failure


def _part_views(buffer, count, kinds):
    """The arrays of `count` rows that a part's buffer holds one after the other, one for
    each (trailing shape, dtype) of `kinds`, each started on 8 bytes (buffer None: only
    its size in bytes)."""
    views, start = [], 0
    for tail, dtype in kinds:
        size = count * int(np.prod(tail, dtype=np.int64)) * np.dtype(dtype).itemsize
        if buffer is not None:
            views.append(buffer[start:start + size].view(dtype).reshape((count,) + tuple(tail)))
        start += -(-size // 8) * 8
    return views if buffer is not None else start


def _free_requests(requests):
    """Free persistent requests (MPI warns at finalize about any left) and forget them."""
    for request in requests:
        if request:
            request.Free()
    requests.clear()


@kernel
def pack_ghosts(x, v, omega, index, lo, hi, shift, axis, out):
    """Rows lo[s]:hi[s] of the ghosts' send buffer (every direction in one buffer, one
    call per step): x, v, omega of particle index[k], shifted across a periodic end."""
    for s in range(lo.shape[0]):
        for k in range(lo[s], hi[s]):
            i = index[k]
            for c in range(3):
                out[k, c] = x[i, c]
                out[k, 3 + c] = v[i, c]
                out[k, 6 + c] = omega[i, c]
            out[k, axis] += shift[s]


@kernel
def unpack_ghosts(buf, lo, hi, first, x, v, omega):
    """Rows lo[s]:hi[s] of the receive buffer into ghost first + k (the buffer holds the
    ghosts in their order, every direction)."""
    for s in range(lo.shape[0]):
        for k in range(lo[s], hi[s]):
            i = first + k
            for c in range(3):
                x[i, c] = buf[k, c]
                v[i, c] = buf[k, 3 + c]
                omega[i, c] = buf[k, 6 + c]


class SharedGhosts:
    """A window shared by the ranks of one node (MPI_Win_allocate_shared): each rank's
    segment holds, for two alternating updates and each direction, x, v and omega of
    the contact ghosts it sends; a neighbour on the node copies them straight into its
    ghosts' rows: one copy each side, and the step's reduction no longer carries the
    messages (two ranks of the project machine at 50,000 particles: the step in 0.91x
    the time of the messages', jobs/bench/README.md)."""

    def __init__(self, node, directions, rows):
        self.rows, self.parity = rows, 0
        shape = (2, directions, 3, rows, 3)
        try:
            self.window = MPI.Win.Allocate_shared(int(np.prod(shape)) * 8, 8, comm=node)
        except MPI.Exception as error:       # no shared memory here (a container's small /dev/shm, say)
            raise RunError(f"decomposition.ghost_transport = 'auto': the ranks of this node could not share a "
                           f"window of {np.prod(shape) * 8 / 1e6:.3g} MB ({error.Get_error_string()}); "
                           "set decomposition.ghost_transport = \"messages\"") from None
        self.window.Lock_all(MPI.MODE_NOCHECK)        # one passive epoch: Sync orders the copies
        self.mine = np.ndarray(buffer=self.window.tomemory(), dtype=np.float64, shape=shape)
        self.theirs = {}
        for q in range(node.Get_size()):
            memory, _ = self.window.Shared_query(q)
            self.theirs[q] = np.ndarray(buffer=memory, dtype=np.float64, shape=shape)

    def write(self, parity, tag, state, rows):
        """rows: a slice (the face's rows lie as one run) or the indices to gather."""
        out = self.mine[parity, tag]
        run = isinstance(rows, slice)
        count = rows.stop - rows.start if run else len(rows)
        for f, array in enumerate((state.x, state.v, state.omega)):
            if run:
                out[f, :count] = array[rows]
            else:
                np.take(array, rows, axis=0, out=out[f, :count])

    def publish(self):
        self.window.Sync()

    def read(self, parity, tag, source, state, rows, shift, axis):
        got = self.theirs[source][parity, tag]
        count = rows.stop - rows.start
        for f, array in enumerate((state.x, state.v, state.omega)):
            array[rows] = got[f, :count]
        if shift:
            state.x[rows, axis] += shift

    def free(self):
        """Collective over the node (a rebuild that needs more room)."""
        self.theirs, self.mine = {}, None
        self.window.Unlock_all()
        self.window.Free()


class SlabDomain:
    def __init__(self, comm, box, axis, halo, balance_interval=0, balance_weight="count", contact_halo=None,
                 ghost_transport="auto", node=None):
        self.comm = comm
        self.rank, self.size = comm.Get_rank(), comm.Get_size()
        self.is_root = self.rank == 0
        self.box = box
        self.axis = "xyz".index(axis)
        self.length = float(box.lengths[self.axis])
        self.periodic_axis = bool(box.periodic[self.axis])
        self.halo = float(halo)
        # ghosts within this of the face take part in contacts and move every step; the
        # deeper ones (a radiation halo) only when a model asks (update_ghosts(deep=True))
        self.contact_halo = float(halo if contact_halo is None else min(contact_halo, halo))
        self.balance_interval = balance_interval
        self.balance_weight = balance_weight
        self.bounds = np.linspace(0.0, self.length, self.size + 1)
        self.bytes_sent = 0          # cumulative, for the scaling report
        self.n_ghosts = 0
        self.migrated = 0            # cumulative count of particles this rank sent away
        self._neighbours()
        self._update_frame()
        self._send = []
        self._updates = {}            # deep: (requests, pack segments and shifts, unpack segments, bytes, receive shifts)
        self._pending = None
        self._persistent = []         # every live persistent request: freed at the next rebuild,
        weakref.finalize(self, _free_requests, self._persistent)   # or when the domain goes / at exit
        self._one, self._one_out = np.zeros(1), np.zeros(1)
        # the contact ghosts' update between ranks of one node through a shared window
        # (ghost_transport = "auto"; "messages": MPI messages between all ranks). node: the
        # ranks that share memory with this one (None: MPI_COMM_TYPE_SHARED); smaller groups
        # run, on one machine, what ranks on different nodes of a cluster do
        if ghost_transport != "auto":
            self._node = None
        else:
            self._node = comm.Split_type(MPI.COMM_TYPE_SHARED) if node is None else node
        self._node_rank = {}          # rank of comm -> rank in the node's communicator, for those on this node
        if self._node is not None:
            node_ranks = MPI.Group.Translate_ranks(comm.Get_group(), list(range(self.size)), self._node.Get_group())
            self._node_rank = {r: q for r, q in enumerate(node_ranks) if q != MPI.UNDEFINED}
        self._window = None           # SharedGhosts of the current capacity
        self._shared_sends, self._shared_recvs, self._pending_shared = [], [], None
        self._synced = False          # a reduction ran since the ghost update began

    # ----- geometry
    def _neighbours(self):
        r, k = self.rank, self.size
        self.down = (r - 1) % k if (r > 0 or self.periodic_axis) else MPI.PROC_NULL
        self.up = (r + 1) % k if (r < k - 1 or self.periodic_axis) else MPI.PROC_NULL

    def _update_frame(self):
        a, lo, hi = self.axis, self.bounds[self.rank], self.bounds[self.rank + 1]
        origin = np.zeros(3)
        extent = self.box.lengths.copy()
        periodic = self.box.periodic.copy()
        origin[a] = lo - self.halo
        extent[a] = hi - lo + 2.0 * self.halo
        periodic[a] = 0
        self.frame = Frame(origin, extent, periodic)

    def owner(self, coordinate):
        return np.clip(np.searchsorted(self.bounds[1:-1], coordinate, side="right"), 0, self.size - 1)

    def owns(self, x):
        """Which of these positions (wrapped into the box) this rank owns."""
        return self.owner(x[:, self.axis]) == self.rank

    def start_range(self):
        """The z range whose particles this rank owns at the start, for a start state
        built per slab (None: slabs along another axis, every rank builds it all)."""
        return (float(self.bounds[self.rank]), float(self.bounds[self.rank + 1])) if self.axis == 2 else None

    def owned_part(self, state):
        """This rank's share of a full state that every rank built identically."""
        return ParticleState.from_fields(state.fields(self.owns(state.x)))

    def scatter_owned(self, state):
        """Each rank's rows of a start-state file the root parsed whole (a FileState,
        positions wrapped into the box; None elsewhere): read once, sent in pieces."""
        if not self.is_root:
            return self.comm.recv(source=0, tag=_SCATTER_TAG)
        if state is None:
            raise RuntimeError("the root of the run's ranks holds no parsed start-state file; "
                               "load the scene on the same ranks as the run")
        owner = self.owner(state.x[:, self.axis])
        for r in range(1, self.size):        # one piece at a time: the root holds the file and one piece
            self.comm.send(state.rows(owner == r), dest=r, tag=_SCATTER_TAG)
        return state.rows(owner == 0)

    def packed_in_blocks(self, job):
        """A random packing's generation blocks (pdem.packing.PackingBlocks) shared among
        the ranks: block b is packed by the rank whose slab holds its centre, face k is
        healed by the packer of the block below it (the block above sends it its layer
        and gets it back healed), and then every particle goes to the rank that owns
        it. The same particles as one process's blocked_packing, since every step
        depends on its own blocks alone. A rank packs about count/K blocks (none where
        the ranks outnumber the blocks) and holds only those, instead of every block
        within reach of its slab. Returns this rank's x, radius, ids (ids ascending). A
        packing or a face that fails on one rank raises its SceneError on every rank."""
        count = job.count
        packer = self.owner(np.array([job.centre(b) for b in range(count)]))
        mine, failure = {}, None
        try:
            mine = {b: job.pack(b) for b in range(count) if packer[b] == self.rank}
        except SceneError as err:
            failure = err
        self._raise_from_any(failure)           # before any message: nobody waits for a missing block
        faces = [(k, k - 1, k % count) for k in range(1, count + 1)] if count > 1 else []
        sent, layer_rows = [], {}
        for k, below, above in faces:        # the layers above faces healed elsewhere, to their healers
            if packer[above] == self.rank and packer[below] != self.rank:
                rows = layer_rows[k] = job.upper_rows(mine[above], k)
                sent.append(self.comm.isend((mine[above][0][rows], mine[above][1][rows]), dest=int(packer[below]),
                                            tag=_BLOCK_TAG + k))
        for k, below, above in faces:
            if packer[below] != self.rank:
                continue
            remote = packer[above] != self.rank
            try:
                if not remote:
                    job.heal_blocks(k, mine[below], mine[above])
                    continue
                rows = job.lower_rows(mine[below], k)
                lower = (mine[below][0][rows], mine[below][1][rows])
                upper = self.comm.recv(source=int(packer[above]), tag=_BLOCK_TAG + k)
                job.heal(k, lower, upper)
                mine[below][0][rows] = lower[0]
            except SceneError as err:        # the layers still go back: every message is matched
                failure = failure or err
            finally:
                if remote:
                    sent.append(self.comm.isend(upper[0], dest=int(packer[above]), tag=_BLOCK_TAG + k))
        for k, below, above in faces:        # and back, healed
            if packer[above] == self.rank and packer[below] != self.rank:
                mine[above][0][layer_rows[k]] = self.comm.recv(source=int(packer[below]), tag=_BLOCK_TAG + k)
        MPI.Request.Waitall(sent)
        self._raise_from_any(failure)
        x, radius, ids = job.joined(mine, 0.0, job.box[2])
        owner = self.owner(x[:, 2])
        by_owner = np.argsort(owner, kind="stable")                   # one pass, not a mask per rank
        cuts = np.searchsorted(owner[by_owner], np.arange(self.size + 1))
        pieces = self.comm.alltoall([(x[rows], radius[rows], ids[rows])
                                     for rows in (by_owner[a:b] for a, b in zip(cuts[:-1], cuts[1:]))])
        ids = np.concatenate([p[2] for p in pieces])
        order = np.argsort(ids, kind="stable")
        return np.concatenate([p[0] for p in pieces])[order], np.concatenate([p[1] for p in pieces])[order], ids[order]

    def _raise_from_any(self, failure):
        """The SceneError `failure` of any rank (None: none here) raised on every rank."""
        failures = [f for f in self.comm.allgather(None if failure is None else (failure.key, failure.value,
                                                                                 failure.allowed)) if f is not None]
        if failures:
            raise SceneError(*failures[0])

    def repeated_ids(self, ids):
        """The ids (sorted) held by more than one particle over all ranks, on every rank:
        each id is counted on rank id mod size (memory O(N/K))."""
        ids = np.asarray(ids, dtype=np.int64)
        home = ids % self.size
        mine = np.concatenate(self.comm.alltoall([ids[home == r] for r in range(self.size)]))
        values, counts = np.unique(mine, return_counts=True)
        return np.sort(np.concatenate(self.comm.allgather(values[counts > 1])))

    # ----- declared state (checkpoints)
    def declare(self):
        return Declared(scalars={"axis": self.axis, "bounds": self.bounds.copy()},
                        accumulators={"migrated": float(self.migrated)})

    def restore(self, scalars, accumulators):
        """Slab faces of the checkpoint where they fit this rank count and axis (equal
        slabs otherwise); this rank's share of the migration count."""
        bounds = np.asarray(scalars["bounds"], dtype=np.float64)
        if int(scalars["axis"]) == self.axis and len(bounds) == self.size + 1:
            self.bounds = bounds.copy()
            self._update_frame()
        self.migrated = int(accumulators["migrated"])

    def close(self):
        """Free the shared window and the node's communicator (collective: every rank at
        the end of a run that succeeded; a failed one leaves them to MPI_Finalize, since a
        rank that failed alone would wait here for the others)."""
        if self._window is not None:
            self._window.free()
            self._window = None
        if self._node is not None:
            self._node.Free()
            self._node = None
        self._shared_sends, self._shared_recvs = [], []

    # ----- reductions
    def sum(self, value):
        if np.ndim(value):
            value = np.ascontiguousarray(value, dtype=np.float64)
            out = np.empty_like(value)
            self.comm.Allreduce(value, out, op=MPI.SUM)
            self._synced = True
            return out
        self._synced = True
        return self.comm.allreduce(value, op=MPI.SUM)

    def max(self, value):
        """Largest value over ranks of a float or, elementwise (as a list), of a short
        sequence (every step: the buffer form, no pickling). NaN is not ordered: callers
        that must see a NaN on any rank pass it as +inf."""
        if isinstance(value, (list, tuple, np.ndarray)):
            value = np.asarray(value, dtype=np.float64)
            out = np.empty_like(value)
            self.comm.Allreduce(value, out, op=MPI.MAX)
            self._synced = True
            return out.tolist()
        self._one[0] = value
        self.comm.Allreduce(self._one, self._one_out, op=MPI.MAX)
        self._synced = True
        return float(self._one_out[0])

    def gather_objects(self, value):
        """A list of every rank's `value` on the root (None elsewhere)."""
        return self.comm.gather(value, root=0)

    def broadcast(self, value):
        """The root's `value` on every rank."""
        return self.comm.bcast(value, root=0)

    def stream_to_root(self, arrays, consume, prepare=None):
        """Every rank's `arrays` (as many on every rank) joined on the root, one array at a
        time: the root calls prepare(starts, shapes) once (starts[r, k]: the first row of
        rank r's k-th array in the joined k-th array, whose shape is shapes[k]), then
        consume(k, first row, array) for its own arrays and each other rank's in rank
        order, receiving the next only once it consumed the last, so it never holds more
        than one array of another rank (a checkpoint of N particles does not gather N on
        the root). As buffers, not pickles. An exception of prepare or consume is raised
        once everything has arrived: no sender is left waiting."""
        shapes = self.comm.gather([(np.shape(a), np.asarray(a).dtype.str) for a in arrays], root=0)
        if not self.is_root:
            for a in arrays:
                if np.size(a):
                    self.comm.Send(np.ascontiguousarray(a), dest=0, tag=_STREAM_TAG)
            return
        rows = np.array([[shape[0] for shape, _ in rank_shapes] for rank_shapes in shapes], dtype=np.int64)
        starts = np.vstack([np.zeros((1, len(arrays)), dtype=np.int64), np.cumsum(rows, axis=0)])
        # the trailing shape of a rank that has rows (one without may hold (0,))
        joined = [(int(starts[-1, k]),) + tuple(shapes[int(np.argmax(rows[:, k]))][k][0][1:]) for k in range(len(arrays))]
        failure = _kept_failure(None, prepare, starts, joined)
        for rank in range(self.size):
            for k, (shape, dtype) in enumerate(shapes[rank]):
                if rank == 0:
                    array = np.asarray(arrays[k])
                else:
                    array = np.empty(shape, dtype=dtype)
                    if array.size:
                        self.comm.Recv(array, source=rank, tag=_STREAM_TAG)
                failure = _kept_failure(failure, consume, k, int(starts[rank, k]), array)
                del array
        if failure is not None:
            raise failure

    def gather(self, arrays):
        """Concatenated arrays of all ranks on the root (None elsewhere), each rank's
        received straight into its rows (stream_to_root: no pickles, and no rank's
        arrays held beside the joined ones). Small arrays only (per_rank snapshots' row
        counts): it joins everything on the root; snapshots go by stream_in_key_order."""
        joined = []

        def allocate(starts, shapes):
            joined.extend(np.empty(shape, dtype=np.asarray(a).dtype) for shape, a in zip(shapes, arrays))

        def place(k, first, array):
            joined[k][first:first + len(array)] = array
        self.stream_to_root(arrays, place, allocate)
        return tuple(joined) if self.is_root else None

    def stream_in_key_order(self, keys, arrays, consume, prepare=None, part_rows=PART_ROWS):
        """Every rank's rows (keys: int64, unique over the ranks; arrays: a value per row
        each) joined on the root in key order, one part of the key range at a time: the
        root calls prepare(shapes, dtypes) once (the joined arrays'), then consume(first
        row, arrays) for every part in order, each part's rows gathered from the ranks
        that hold some and merged, so the root holds one part, not the whole (a gathered
        snapshot of N particles). A part holds at most part_rows rows, however sparse or
        clumped the keys (key_parts). Each rank sends a part's rows as one buffer, all arrays in it,
        so however the ids are spread over the ranks (mixed over a long run) the root
        receives at most one message per rank and part (1e8 particles on 400 ranks: 6e5,
        against the 18 GB they carry). An exception of prepare or consume is raised once
        everything has arrived: no sender is left waiting."""
        keys = np.asarray(keys, dtype=np.int64)
        arrays = [np.asarray(a) for a in arrays]
        n = len(keys)
        ends = np.array([keys.min(), -keys.max()] if n else [np.iinfo(np.int64).max] * 2, dtype=np.int64)
        self.comm.Allreduce(MPI.IN_PLACE, ends, op=MPI.MIN)          # the lowest and the highest key
        total = self.comm.allreduce(n, op=MPI.SUM)
        if total:
            def summed(counts):
                self.comm.Allreduce(MPI.IN_PLACE, counts, op=MPI.SUM)
                return counts
            order, edges, bounds = key_parts(keys, ends[0], -ends[1], total, part_rows, summed)
        else:
            order, edges, bounds = np.zeros(0, dtype=np.int64), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.int64)
        layout = self.comm.gather(([(a.shape, a.dtype.str) for a in arrays], np.diff(bounds)), root=0)

        def rows_of(part):
            return order[bounds[part]:bounds[part + 1]]
        if not self.is_root:
            kinds = [(a.shape[1:], a.dtype) for a in [keys] + arrays]
            for part in np.nonzero(np.diff(bounds))[0]:
                rows = rows_of(part)
                buffer = np.empty(_part_views(None, len(rows), kinds), dtype=np.uint8)
                for view, a in zip(_part_views(buffer, len(rows), kinds), [keys] + arrays):
                    np.take(a, rows, axis=0, out=view)          # straight into the buffer: no second copy
                self.comm.Send(buffer, dest=0, tag=_KEY_ORDER_TAG)
            return
        counts = np.array([rank_counts for _, rank_counts in layout], dtype=np.int64).reshape(self.size, -1)
        held = np.argmax(counts.sum(axis=1))                 # a rank without rows may hold (0,)
        tails = [tuple(layout[held][0][k][0][1:]) for k in range(len(arrays))]
        dtypes = [a.dtype for a in arrays]
        kinds = [((), np.dtype(np.int64))] + list(zip(tails, dtypes))      # a buffer: the keys, then each array
        failure = _kept_failure(None, prepare, [(total,) + tail for tail in tails], dtypes)
        first = 0
        for part in range(len(edges) - 1):
            pieces = []
            for rank in np.nonzero(counts[:, part])[0]:
                if rank == 0:
                    rows = rows_of(part)
                    pieces.append([keys[rows]] + [a[rows] for a in arrays])
                    continue
                count = int(counts[rank, part])
                buffer = np.empty(_part_views(None, count, kinds), dtype=np.uint8)
                self.comm.Recv(buffer, source=int(rank), tag=_KEY_ORDER_TAG)
                pieces.append(_part_views(buffer, count, kinds))
            if not pieces:
                continue
            if len(pieces) == 1:
                joined = pieces[0][1:]
            else:                                   # ranks' rows interleave in key order: merge them
                merged = np.argsort(np.concatenate([p[0] for p in pieces]), kind="stable")
                joined = [np.concatenate([p[k] for p in pieces])[merged] for k in range(1, len(kinds))]
            del pieces
            failure = _kept_failure(failure, consume, first, joined)
            first += len(joined[0]) if joined else 0
            del joined
        if failure is not None:
            raise failure

    def imbalance(self, n_owned):
        counts = self.comm.allgather(n_owned)
        return max(counts) / max(np.mean(counts), 1e-300)

    def abort(self, code=1):
        self.comm.Abort(code)

    # ----- load balance
    def balance(self, state, cost):
        """Move the slab faces so that every slab carries the same total cost
        (particle count or pair count), keeping each slab at least a halo thick."""
        n = state.n_owned
        bins = 4096
        local, _ = np.histogram(state.x[:n, self.axis], bins=bins, range=(0.0, self.length), weights=cost)
        total = self.sum(local.astype(np.float64))
        cumulative = np.concatenate([[0.0], np.cumsum(total)])
        edges = np.linspace(0.0, self.length, bins + 1)
        targets = cumulative[-1] * np.arange(1, self.size) / self.size
        inner = np.interp(targets, cumulative, edges)
        bounds = np.concatenate([[0.0], inner, [self.length]])
        for k in range(1, self.size):                 # at least a halo thick, forwards
            bounds[k] = max(bounds[k], bounds[k - 1] + self.halo)
        for k in range(self.size - 1, 0, -1):         # and backwards
            bounds[k] = min(bounds[k], bounds[k + 1] - self.halo)
        self.bounds = bounds
        self._update_frame()

    # ----- migration
    def migrate(self, state, fields, pair_tables):
        """Send owned particles whose coordinate left the slab to their new owner,
        with their declared per-particle fields and every row of the declared pair
        tables ({name: (unordered id-pair keys, values)}: contact springs, radiation
        pair factors) they take part in. Returns the new state, fields and tables."""
        state.drop_ghosts()
        dest = self.owner(state.x[:, self.axis])
        leaving = dest != self.rank
        self.migrated += int(leaving.sum())
        outgoing = [None] * self.size
        ends = {name: split_pair_key(keys) for name, (keys, _) in pair_tables.items()}
        for q in np.unique(dest[leaving]):
            sel = dest == q
            ids = np.sort(state.ids[sel])
            tables = {}
            for name, (keys, values) in pair_tables.items():
                rows = has_end_among(*ends[name], ids)
                tables[name] = (keys[rows], values[rows])
                self.bytes_sent += int(rows.sum()) * (8 + values[0:1].nbytes)
            outgoing[q] = (state.fields(sel), {k: v[sel] for k, v in fields.items()}, tables)
            self.bytes_sent += int(sel.sum()) * (17 * 8 + sum(v[sel][0].nbytes for v in fields.values()))
        incoming = [p for p in self.comm.alltoall(outgoing) if p is not None]
        keep = ~leaving
        particle = {name: _kept_then_arrived(getattr(state, name), keep, [p[0][name] for p in incoming])
                    for name in ParticleState.FIELDS}
        fields = {k: _kept_then_arrived(v, keep, [p[1][k] for p in incoming]) for k, v in fields.items()}
        if incoming:
            pair_tables = {name: tuple(np.concatenate([table[m]] + [p[2][name][m] for p in incoming]) for m in range(2))
                           for name, table in pair_tables.items()}
        return ParticleState.from_fields(particle), fields, pair_tables

    # ----- ghosts
    def _depths(self, x, n):
        """Distance of the first n (owned) centres from the lower and the upper face."""
        c = x[:n, self.axis]
        return c - self.bounds[self.rank], self.bounds[self.rank + 1] - c

    def _faces_apart(self):
        """Whether the ghosts' sources can lie at the two ends of the owned rows (no
        particle is within the halo of both faces): then the ghost update sends and
        receives the state's own rows, without packing."""
        return self.bounds[self.rank + 1] - self.bounds[self.rank] >= 2.0 * self.halo

    def order_for_ghosts(self, x, n, order):
        """The owned particles' order for the next rebuild (`order`: the cell order of the
        neighbour list), stably regrouped as [contact ghosts down | deeper ghosts down |
        the rest | deeper ghosts up | contact ghosts up]: each face's sources become one
        run of rows at an end, which the ghost update sends as they lie, and receives
        into the ghosts' rows as they arrive. Within each group the cell order stays."""
        if not self._faces_apart():
            return order
        down, up = self._depths(x[order], n)
        group = np.full(n, 2, dtype=np.int8)
        if self.down != MPI.PROC_NULL:
            group[down < self.halo] = 1
            group[down < self.contact_halo] = 0
        if self.up != MPI.PROC_NULL:
            group[up < self.halo] = 3
            group[up < self.contact_halo] = 4
        return order[np.argsort(group, kind="stable")]

    def exchange_ghosts(self, state):
        """Append ghost copies of the neighbours' particles within the halo."""
        n, a = state.n_owned, self.axis
        depths = self._depths(state.x, n)
        plans = []
        for dest, source, depth, shift in (
                (self.down, self.up, depths[0], self.length if self.rank == 0 else 0.0),
                (self.up, self.down, depths[1], -self.length if self.rank == self.size - 1 else 0.0)):
            if dest != MPI.PROC_NULL:
                index = np.nonzero(depth < self.halo)[0]
            else:
                index = np.zeros(0, dtype=np.int64)
            is_near = depth[index] < self.contact_halo
            near = int(np.count_nonzero(is_near))
            # the contact ghosts as one run at the start or the end of what is sent (the
            # rows as order_for_ghosts laid them: a run at an end, near the face outermost)
            if near and not (np.all(is_near[:near]) or np.all(is_near[len(index) - near:])):
                order = np.argsort(~is_near, kind="stable")
                index, is_near = index[order], is_near[order]
            near_at_end = bool(near) and not is_near[0]
            # a run of consecutive rows goes as it lies (the receiver adds the shift)
            direct = bool(np.all(np.diff(index) == 1))
            fields = state.fields(index)
            fields["x"] = fields["x"].copy()
            fields["x"][:, a] += shift
            received = self.comm.sendrecv((fields, near, near_at_end, direct, shift), dest=dest, source=source)
            self.bytes_sent += len(index) * 13 * 8
            plans.append((dest, source, index, shift, near, near_at_end, direct, received))
        ghosts = [p[7][0] for p in plans if p[7] is not None]
        self._free_updates()
        if ghosts:
            state.append_ghosts({name: np.concatenate([g[name] for g in ghosts]) for name in ParticleState.FIELDS})
        self.n_ghosts = len(state.radius) - n
        # every direction's sent rows, its contact ghosts' part, where its ghosts land and
        # in which form each message travels: all fixed until the next rebuild
        # (dest, source, sent rows, their shift, first ghost received, ghosts received)
        self._send, self._runs, self._direct_send, self._direct_recv, self._got_shift = [], [], [], [], []
        first = n
        for dest, source, index, shift, near, near_at_end, direct, received in plans:
            count = 0 if received is None else len(received[0]["radius"])
            got_near, got_near_at_end, got_direct, got_shift = (0, False, True, 0.0) if received is None else received[1:]
            self._send.append((dest, source, np.ascontiguousarray(index, dtype=np.int64), shift, first, count))
            self._runs.append(((len(index) - near, len(index)) if near_at_end else (0, near),
                               (count - got_near, count) if got_near_at_end else (0, got_near)))
            self._direct_send.append(direct)
            self._direct_recv.append(got_direct)
            self._got_shift.append(got_shift)      # what the sender would have added: the receiver adds it
            first += count
        self._size_window()
        self._make_updates(state)

    def _shared(self, rank):
        """Whether the contact ghosts to or from `rank` go through the shared window."""
        return self._window is not None and rank != MPI.PROC_NULL and rank != self.rank and rank in self._node_rank

    def _size_window(self):
        """A shared window with room for every direction's contact ghosts on every rank
        (collective: at each rebuild; grown with room to spare, so rarely allocated)."""
        if self._node is None:
            return
        rows = max([run[0][1] - run[0][0] for run in self._runs] + [0])
        rows = int(self.comm.allreduce(rows, op=MPI.MAX))
        if self._window is None or rows > self._window.rows:
            if self._window is not None:
                self._window.free()
            self._window = SharedGhosts(self._node, len(self._runs), int(1.25 * rows) + 64)

    def _make_updates(self, state):
        """Persistent requests (MPI_Send_init / MPI_Recv_init) of the ghost update, for the
        contact ghosts and for all of them: a step starts and waits for them in two calls.
        A direction whose sent rows are one run (order_for_ghosts) sends x, v and omega as
        they lie, three messages, received into the ghosts' own rows, where the receiver
        adds the periodic shift; otherwise one message from a buffer packed in one call for
        every such direction (the shift added in it), unpacked in one call. A tag per
        direction and field: on two ranks both directions join the same pair of ranks."""
        self._bound = (state.x, state.v, state.omega)
        sent = np.cumsum([0] + [len(p[2]) for p in self._send])
        got = np.cumsum([0] + [p[5] for p in self._send])
        self._ghost_index = np.ascontiguousarray(np.concatenate([p[2] for p in self._send]), dtype=np.int64)
        # the buffers only where some direction packs (offsets as if every direction did)
        self._send_all = np.empty((int(sent[-1]) if not all(self._direct_send) else 0, _GHOST_FIELDS))
        self._recv_all = np.empty((int(got[-1]) if not all(self._direct_recv) else 0, _GHOST_FIELDS))
        self._shared_sends, self._shared_recvs = [], []
        for tag, (dest, source, index, shift, first, count) in enumerate(self._send):
            (lo, hi), (r_lo, r_hi) = self._runs[tag]
            if self._shared(dest) and hi > lo:
                rows = slice(int(index[lo]), int(index[lo]) + hi - lo) if self._direct_send[tag] else index[lo:hi]
                self._shared_sends.append((tag, rows))
            if self._shared(source) and r_hi > r_lo:
                self._shared_recvs.append((tag, self._node_rank[source], slice(first + r_lo, first + r_hi),
                                           self._got_shift[tag]))
        for deep in (False, True):
            requests, packed, pack_shift, unpacked, shifts, nbytes = [], [], [], [], [], 0
            for tag, (dest, source, index, shift, first, count) in enumerate(self._send):
                send_run, recv_run = self._runs[tag]
                lo, hi = (0, len(index)) if deep else send_run
                r_lo, r_hi = (0, count) if deep else recv_run
                nbytes += (hi - lo) * _GHOST_FIELDS * 8
                if not deep and self._shared(source):
                    pass                     # read from the source's window segment (finish_ghost_update)
                elif self._direct_recv[tag]:
                    into = slice(first + r_lo, first + r_hi)
                    for f, array in enumerate(self._bound):
                        requests.append(self.comm.Recv_init(array[into], source=source, tag=_GHOST_TAG + 3 * tag + f))
                    if r_hi > r_lo and self._got_shift[tag]:
                        shifts.append((into, self._got_shift[tag]))
                else:
                    unpacked.append((got[tag] + r_lo, got[tag] + r_hi))
                    requests.append(self.comm.Recv_init(self._recv_all[got[tag] + r_lo:got[tag] + r_hi],
                                                        source=source, tag=_GHOST_TAG + 3 * tag))
                if not deep and self._shared(dest):
                    pass                     # copied into this rank's window segment (begin_ghost_update)
                elif self._direct_send[tag]:
                    start = int(index[lo]) if hi > lo else 0
                    for f, array in enumerate(self._bound):
                        requests.append(self.comm.Send_init(array[start:start + hi - lo], dest=dest,
                                                            tag=_GHOST_TAG + 3 * tag + f))
                else:
                    packed.append((sent[tag] + lo, sent[tag] + hi))
                    pack_shift.append(shift)
                    requests.append(self.comm.Send_init(self._send_all[sent[tag] + lo:sent[tag] + hi], dest=dest,
                                                        tag=_GHOST_TAG + 3 * tag))
            self._persistent.extend(requests)
            self._updates[deep] = (requests, _bounds(packed), np.array(pack_shift, dtype=np.float64), _bounds(unpacked),
                                   nbytes, shifts)

    def _free_updates(self):
        _free_requests(self._persistent)
        self._updates = {}

    def update_ghosts(self, state, deep=False):
        """Positions, velocities and spins of the ghosts within the contact halo, once
        per step; with deep=True of all ghosts (before a radiation update)."""
        self.begin_ghost_update(state, deep)
        self.finish_ghost_update(state)

    def begin_ghost_update(self, state, deep=False):
        """update_ghosts in two halves: start the messages (both directions, non-blocking)
        so that the forces of the rows without a ghost partner are computed while they
        travel; finish_ghost_update waits and unpacks."""
        if not self._updates:
            return
        if state.x is not self._bound[0] or state.v is not self._bound[1] or state.omega is not self._bound[2]:
            self._free_updates()          # the state's arrays were replaced: bind the requests anew
            self._make_updates(state)
        self._pending = self._updates[deep]
        requests, (pack_lo, pack_hi), pack_shift, _, nbytes, _ = self._pending
        self._pending_shared = None
        if not deep and self._window is not None:
            # double-buffered: a buffer is written again two updates later, after a
            # reduction the reader entered only once it had read it
            parity = self._window.parity
            self._window.parity ^= 1
            for tag, rows in self._shared_sends:
                self._window.write(parity, tag, state, rows)
            self._window.publish()
            self._synced = False
            self._pending_shared = parity
        if len(pack_lo):
            pack_ghosts(state.x, state.v, state.omega, self._ghost_index, pack_lo, pack_hi, pack_shift,
                        self.axis, self._send_all)
        MPI.Prequest.Startall(requests)
        self.bytes_sent += nbytes

    def finish_ghost_update(self, state):
        """Wait for the messages of begin_ghost_update and write the ghosts' x, v, omega
        (also before a rebuild: no request may outlive its buffers)."""
        if self._pending is None:
            return
        requests, _, _, (unpack_lo, unpack_hi), _, shifts = self._pending
        self._pending = None
        if self._pending_shared is not None:
            if not self._synced:         # the step's reduction is the usual sync; otherwise one here
                self.comm.Barrier()
            self._window.publish()
            for tag, source, rows, shift in self._shared_recvs:
                self._window.read(self._pending_shared, tag, source, state, rows, shift, self.axis)
            self._pending_shared = None
        MPI.Request.Waitall(requests)
        if len(unpack_lo):
            unpack_ghosts(self._recv_all, unpack_lo, unpack_hi, state.n_owned, state.x, state.v, state.omega)
        for rows, shift in shifts:
            state.x[rows, self.axis] += shift

    def update_ghost_values(self, values):
        """One value per particle (e.g. surface temperatures) from owners to ghosts;
        only models that need it call this, so a scene without them sends nothing."""
        for dest, source, index, _, first, count in self._send:
            out = np.ascontiguousarray(values[index])
            into = np.empty((count,) + values.shape[1:])
            self.comm.Sendrecv(out, dest=dest, recvbuf=into, source=source)
            self.bytes_sent += out.nbytes
            values[first:first + len(into)] = into

    def exchange_pair_values(self, owned, ghosts, values, ids):
        """For pairs (owned i, ghost j) with a value v_ij computed here, return v_ji as
        computed on j's own rank (where the pair is (owned j, ghost i)): each rank
        sends its values to the ranks its ghosts came from."""
        out = np.full(len(owned), np.nan)
        for dest, source, _, _, first, count in self._send:
            mine = (ghosts >= first) & (ghosts < first + count)
            parcel = (ids[owned[mine]], ids[ghosts[mine]], values[mine])
            theirs = self.comm.sendrecv(parcel, dest=source, source=dest)
            if theirs is None or len(theirs[0]) == 0:
                continue
            their_owned, my_owned, their_values = theirs
            keys = pair_key(their_owned, my_owned)
            order = np.argsort(keys)
            want = pair_key(ids[ghosts], ids[owned])
            where = np.clip(np.searchsorted(keys[order], want), 0, len(keys) - 1)
            hit = keys[order][where] == want
            out[hit] = their_values[order][where[hit]]
        if np.any(np.isnan(out)):
            out[np.isnan(out)] = values[np.isnan(out)]   # a pair the other rank does not see: its own value
        return out
