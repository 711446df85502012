"""Checks that must run inside an MPI job: `mpiexec -n K python tests/mpi_worker.py CASE`.
Prints one line `ok ...` on the root and exits 0, or raises (and the job aborts)."""
import os
import sys

import numpy as np
import tomli_w

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from decomposition import make_domain, world          # noqa: E402
from pdem.neighbours import brute_force_pairs          # noqa: E402
from pdem.scene import load_scene                      # noqa: E402
from pdem.simulation import Simulation                 # noqa: E402


def scene(boundary, n_diameters=(8, 8, 12), gdot=0.05, **particles):
    tables = {"particles": {"volume_fraction": 0.55, "diameter": 1.0, "density": 1.0, "seed": 21,
                            "velocity_fluctuation": 0.3, **particles},
              "box": {"boundary": boundary, "size_in_diameters": list(n_diameters)},
              "shear": {"rate": 1.0, "gdot_star": gdot}, "contact": {"friction": 0.5}}
    return load_scene(text=tomli_w.dumps(tables))


def case_ids_conserved(boundary):
    sim = Simulation(scene(boundary), make_domain(scene(boundary)))
    comm = sim.domain.comm
    ids0 = np.sort(np.concatenate(comm.allgather(sim.state.ids[:sim.state.n_owned])))
    crossed_y = 0
    for _ in range(300):
        y_before = sim.state.x[:sim.state.n_owned, 1].copy()
        ids_before = sim.state.ids[:sim.state.n_owned].copy()
        sim.step()
        if sim.state.ids[:sim.state.n_owned].shape == ids_before.shape and np.all(sim.state.ids[:sim.state.n_owned] == ids_before):
            y = sim.state.x[:sim.state.n_owned, 1]
            crossed_y += int(np.sum((y_before < sim.box.lengths[1]) & (y >= sim.box.lengths[1])))
        ids = np.sort(np.concatenate(comm.allgather(sim.state.ids[:sim.state.n_owned])))
        assert len(ids) == len(ids0) and np.array_equal(ids, ids0), "particles lost or duplicated"
    migrated = comm.allreduce(sim.domain.migrated)
    crossed_y = comm.allreduce(crossed_y)
    assert migrated > 0, "no particle crossed a slab face: the test proves nothing"
    if boundary == "lees_edwards":
        assert crossed_y > 0, "no particle crossed y = Ly"
    return f"{len(ids0)} particles, {migrated} migrations, {crossed_y} crossings of y = Ly"


def case_ghost_partners(boundary):
    sim = Simulation(scene(boundary), make_domain(scene(boundary)))
    for _ in range(50):
        sim.step()
    sim.rebuild()
    st, nl = sim.state, sim.nlist
    comm = sim.domain.comm
    # this rank's pairs (by id) within the cutoff of an owned particle
    mine = set()
    for i in range(st.n_owned):
        for k in range(nl.start[i], nl.start[i + 1]):
            a, b = st.ids[i], st.ids[nl.partners[k]]
            mine.add((min(a, b), max(a, b)))
    owned_ids = set(st.ids[:st.n_owned].tolist())
    all_ids = np.concatenate(comm.allgather(st.ids[:st.n_owned]))
    _, wx, _, _, wr = sim.wrapped_owned()
    all_x = np.concatenate(comm.allgather(wx))
    all_r = np.concatenate(comm.allgather(wr))
    brute = brute_force_pairs(all_x, all_r, nl.skin, sim.box.lengths, sim.box.periodic, sim.box.offset)
    expected = {(min(all_ids[i], all_ids[j]), max(all_ids[i], all_ids[j])) for i, j in brute
                if all_ids[i] in owned_ids or all_ids[j] in owned_ids}
    assert mine == expected, f"rank {sim.domain.rank}: {len(mine ^ expected)} pairs differ"
    total = comm.allreduce(len(mine))
    return f"{total} pair entries match brute force; ghosts {comm.allreduce(sim.domain.n_ghosts)}"


def case_balance(boundary):
    tables = scene(boundary)
    tables.raw.setdefault("decomposition", {}).update({"balance_interval": 1})
    balanced = load_scene(text=tomli_w.dumps(tables.raw))
    sim = Simulation(balanced, make_domain(balanced))
    comm = sim.domain.comm
    # a deliberately uneven start: move the slab faces far to one side
    k = sim.domain.size
    sim.domain.bounds = np.concatenate([[0.0], sim.domain.halo * np.arange(1, k) * 1.01, [sim.domain.length]])
    sim.domain._update_frame()
    sim.nlist.set_frame(sim.domain.frame)
    sim.rebuild()
    before = sim.domain.imbalance(sim.state.n_owned)
    sim.step()
    sim.rebuild()    # a step has passed (balance_interval = 1): this rebuild balances
    after = sim.domain.imbalance(sim.state.n_owned)
    assert before > 1.5 and after < 0.5 * (before + 1.0) and after < 1.2, (before, after)
    for _ in range(30):
        sim.step()
    ids = np.concatenate(comm.allgather(sim.state.ids[:sim.state.n_owned]))
    assert len(np.unique(ids)) == sim.n_global
    return f"imbalance {before:.2f} -> {after:.3f}"


def case_balance_time(boundary):
    """balance_weight = "time": rank 0 spent three times the compute seconds of rank 1
    (as on a busier core) for the same count, so its particles cost 3 c, the others c:
    the face moves to where that cost splits evenly (3 z = 3 (L/2 - z) + L/2:
    z = L/3), leaving rank 0 a third of the
    particles (repeated balances go on towards the quarter at which the times are
    equal), to the resolution of the histogram and the particles' discreteness."""
    tables = scene(boundary)
    tables.raw.setdefault("decomposition", {}).update({"balance_interval": 1, "balance_weight": "time"})
    timed = load_scene(text=tomli_w.dumps(tables.raw))
    sim = Simulation(timed, make_domain(timed))
    comm = sim.domain.comm
    if sim.domain.size != 2:
        return "needs two ranks"
    sim.step()
    for key in sim.timers:
        sim.timers[key] = 0.0
    sim.timers["force"] = 3.0 if sim.domain.rank == 0 else 1.0
    sim._compute_at_balance = 0.0
    sim.rebuild()
    share = sim.state.n_owned / comm.allreduce(sim.state.n_owned)
    expected = 1.0 / 3.0 if sim.domain.rank == 0 else 2.0 / 3.0
    assert abs(share - expected) < 0.03, (sim.domain.rank, share)
    for _ in range(20):
        sim.step()
    ids = np.concatenate(comm.allgather(sim.state.ids[:sim.state.n_owned]))
    assert len(np.unique(ids)) == sim.n_global
    return f"slab shares {comm.allgather(round(share, 3))} for compute times 3 : 1"


def case_one_rank_without_ghosts(boundary):
    """All particles in the lower half of the box (z < 0.4 Lz): the upper rank owns
    none and the lower one receives no ghosts, while the lower one still sends its
    face particles up (so its non-blocking sends must be completed on a path that has
    no ghosts to wait for). The run matches one rank's to round-off."""
    from decomposition import SerialDomain
    from pdem.simulation import initial_state
    tables = scene(boundary, n_diameters=(8, 8, 16))
    sim_scene = load_scene(text=tomli_w.dumps(tables.raw))
    domain = make_domain(sim_scene)
    comm = domain.comm
    from pdem.box import Box
    d = sim_scene.derived
    full = initial_state(sim_scene, Box(d.box, boundary, d.shear_rate, d.wall_velocity))
    lower = full.x[:, 2] < 0.4 * d.box[2]
    from pdem.particles import ParticleState
    part = ParticleState.from_fields(full.fields(lower))
    serial = Simulation(sim_scene, SerialDomain(), state=ParticleState.from_fields(full.fields(lower)))
    sim = Simulation(sim_scene, domain, state=part)
    sim.step()
    serial.step()
    owned = comm.allgather(sim.state.n_owned)
    ghosts = comm.allgather(len(sim.state.radius) - sim.state.n_owned)
    for _ in range(60):
        sim.step()
        serial.step()
    ids, x, _, _, _ = sim.wrapped_owned()
    all_ids, all_x = np.concatenate(comm.allgather(ids)), np.concatenate(comm.allgather(x))
    s_ids, s_x, _, _, _ = serial.wrapped_owned()
    a, b = np.argsort(all_ids), np.argsort(s_ids)
    assert np.array_equal(all_ids[a], s_ids[b])
    assert np.abs(all_x[a] - s_x[b]).max() < 1e-9, np.abs(all_x[a] - s_x[b]).max()
    assert 0 in owned and 0 in ghosts, (owned, ghosts)        # the case the test is for
    return f"owned {owned}, ghosts {ghosts}: matches one rank"


def _ghost_run(boundary, height, depth, packed, transport="auto", grow=False, node=None, steps=150):
    """`steps` steps on a slab domain of its own (halo `depth` times the scene's; a contact
    halo as the scene's). packed: None (as the domain chooses), or the
    forms forced per direction (True: packed), alike on every rank, so each message's
    sender and receiver agree. node: the ranks taken as sharing memory (None: MPI's).
    Returns the forms, whether a shifted ghost arrived, the directions sent and received
    through the window, and the owned ids, x, v, omega in id order."""
    from decomposition.slab import SharedGhosts, SlabDomain
    tables = scene(boundary, n_diameters=(8, 8, height))
    d = tables.derived
    domain = make_domain(tables)
    domain = SlabDomain(domain.comm, domain.box, "z", depth * d.halo_width, contact_halo=d.contact_halo_width,
                        ghost_transport=transport, node=node)
    sim = Simulation(tables, domain)
    shared = sum(len(rows) if not isinstance(rows, slice) else rows.stop - rows.start
                 for _, rows in domain._shared_sends)
    assert (shared > 0) == (transport == "auto"), (transport, shared)     # the path under test is taken
    if grow:             # a window too small for the ghosts: the next rebuild must make a larger one
        domain._window.free()
        domain._window = SharedGhosts(domain._node, 2, 1)
    if packed:
        exchange = domain.exchange_ghosts

        def exchange_packed(state):
            exchange(state)
            domain._free_updates()
            domain._direct_send = [not p for p in packed]
            domain._direct_recv = [not p for p in packed]
            domain._make_updates(state)
        domain.exchange_ghosts = exchange_packed
    sim.rebuild()
    if grow:
        assert domain._window.rows >= shared, (domain._window.rows, shared)
    forms = set(domain._direct_send) | set(domain._direct_recv)
    routes = (len(domain._shared_sends), len(domain._shared_recvs))     # directions through the window
    builds = sim.nlist.builds
    shifted = any(shifts for *_, shifts in domain._updates.values())
    for step in range(steps):
        sim.step()
        if step % 10 == 0:
            _check_ghosts(sim, near_only=True)
            sim.domain.update_ghosts(sim.state, deep=True)
            _check_ghosts(sim, near_only=False)
    assert sim.nlist.builds > builds, "no rebuild in the steps: the update's routes were made once only"
    ids, x, v, omega, _ = sim.wrapped_owned()
    order = np.argsort(ids)
    domain.close()
    return forms, shifted, routes, ids[order], x[order], v[order], omega[order]


def _check_ghosts(sim, near_only):
    st, domain = sim.state, sim.domain
    n, a = st.n_owned, domain.axis
    lo, hi = domain.bounds[domain.rank], domain.bounds[domain.rank + 1]
    owners = {}
    for part in domain.comm.allgather((st.ids[:n], st.x[:n], st.v[:n], st.omega[:n])):
        owners.update({int(i): (x, v, w) for i, x, v, w in zip(*part)})
    checked = 0
    for g in range(n, len(st.radius)):
        # a contact ghost for sure: within the contact halo less what it may have moved since the rebuild
        outside = max(lo - st.x[g, a], st.x[g, a] - hi)
        if near_only and outside >= domain.contact_halo - 0.5 * sim.nlist.skin:
            continue
        x, v, w = owners[int(st.ids[g])]
        shift = st.x[g, a] - x[a]
        assert shift in (0.0, domain.length, -domain.length), shift
        assert outside < domain.halo + sim.nlist.skin, (outside, domain.halo)     # in this rank's frame
        assert st.x[g, a] == x[a] + shift and np.array_equal(np.delete(st.x[g], a), np.delete(x, a))
        if not near_only:     # a step's closing half-kick changes v and omega after its update
            assert np.array_equal(st.v[g], v) and np.array_equal(st.omega[g], w)
        checked += 1
    assert checked > 0


def case_ghost_update_forms(boundary):
    """The ghost update sends a face's rows as they lie (order_for_ghosts makes them one
    run at each end; the receiver adds the periodic shift) or packs them. For slabs wider
    than two halos and thinner ones, with every ghost a contact ghost or with a halo three
    times deeper (as radiation asks): after each step the contact ghosts hold their
    owners' x exactly (shifted by the box length across the periodic ends), after a deep
    update every ghost holds x, v and omega, and 150 steps with every message packed end
    where the direct messages end, to the bit (the same rows, the same arithmetic), as
    do 150 steps with one direction packed and the other direct. The contact ghosts
    travel through the node's shared window (ghost_transport = "auto", what two ranks of
    one machine use) or as MPI messages ("messages"): the same to the bit, also when the
    window has to grow at a rebuild."""
    comm = world()[0]
    done = []
    for height, depth in ((12, 1.0), (20, 3.0), (12, 3.0)):
        direct = _ghost_run(boundary, height, depth, None)
        apart = height / comm.Get_size() >= 2.0 * depth * scene(boundary).derived.halo_width
        if apart:
            assert direct[0] == {True}, direct[0]
            assert comm.allreduce(int(direct[1])) > 0, "no rank received shifted ghosts: the shift went untested"
            for forced in ((True, True), (False, True)):      # all packed; one direction packed
                packed = _ghost_run(boundary, height, depth, forced)
                assert packed[0] == {False} if all(forced) else {False, True}, packed[0]
                for a, b in zip(direct[3:], packed[3:]):
                    assert np.array_equal(a, b), forced
            for transport, grow in (("messages", False), ("auto", True)):
                other = _ghost_run(boundary, height, depth, None, transport, grow)
                for a, b in zip(direct[3:], other[3:]):
                    assert np.array_equal(a, b), (transport, grow)
        done.append(f"{height} d tall, halo x{depth:g}: "
                    f"{'direct, packed, shared and messages agree' if apart else 'packed'}")
    return "ghosts equal their owners; " + "; ".join(done)


def case_ranks_on_two_nodes(boundary):
    """Four ranks taken as two nodes of two (node = comm.Split): each rank has one
    neighbour on its node, whose contact ghosts go through the shared window, and one on
    the other node, whose go as MPI messages, in the same update (what every slab face
    between two nodes of a cluster does). 60 steps end where they end with every ghost
    sent as a message and with all four ranks on one node, to the bit, with the ghosts
    checked against their owners along the way; with the rows as they lie and packed."""
    comm, size, rank = world()
    assert size == 4, "run with mpiexec -n 4"
    done = []
    for height, depth in ((24, 1.0), (24, 3.0)):
        messages = _ghost_run(boundary, height, depth, None, "messages", steps=60)
        one_node = _ghost_run(boundary, height, depth, None, "auto", steps=60)
        two_nodes = _ghost_run(boundary, height, depth, None, "auto", node=comm.Split(rank // 2, rank), steps=60)
        assert one_node[2] == (2, 2), one_node[2]           # both neighbours through the window
        assert two_nodes[2] == (1, 1), two_nodes[2]         # one through the window, one by messages
        assert messages[2] == (0, 0), messages[2]
        for a, b, c in zip(messages[3:], one_node[3:], two_nodes[3:]):
            assert np.array_equal(a, b) and np.array_equal(a, c)
        done.append(f"{height} d tall, halo x{depth:g} ({'direct' if messages[0] == {True} else 'packed'})")
    return "window and messages mixed per face agree with either alone: " + "; ".join(done)


def case_checkpoint_read_per_rank(boundary):
    """A checkpoint of two ranks whose disk fills while the root writes it fails on every
    rank and leaves no file behind; written again, and resumed: each rank reads only its own rows of every
    particle dataset and pair table on the rank count that wrote it (no read larger than
    what it owns), and its slab in chunks of CHUNK_ROWS on another (taken as three ranks
    here: no read beyond a chunk); both give it the same particles and springs, as does
    a file without the rows' starts, whose rank columns are scanned."""
    import tempfile
    import h5py
    import pdem.particles as particles
    from pdem.checkpoint import Checkpoint, Checkpointer
    comm, size, rank = world()
    folder = comm.bcast(tempfile.mkdtemp() if rank == 0 else None)
    tables = scene(boundary)
    tables = load_scene(text=tomli_w.dumps({**tables.raw, "output": {"file": os.path.join(folder, "run.h5")}}))
    sim = Simulation(tables, make_domain(tables))
    sim.run(60)
    writer = Checkpointer(tables, sim.domain)
    # the disk fills while the root writes the third array: every rank gets the error
    # (the root drained the other ranks' arrays first: no rank waits forever), no .tmp stays
    import pdem.checkpoint as checkpoint
    from pdem.errors import OutputError
    put = checkpoint._CheckpointFile.put
    written = []

    def full_disk(self, k, first, array):
        written.append(k)
        if len(written) == 3:
            raise OSError(28, "No space left on device")
        put(self, k, first, array)
    checkpoint._CheckpointFile.put = full_disk
    try:
        writer.write(sim, None)
        raise AssertionError("the full disk went unnoticed")
    except OutputError as error:
        assert "No space left on device" in str(error), error
    finally:
        checkpoint._CheckpointFile.put = put
    assert not [name for name in os.listdir(folder) if name.endswith(".tmp")], os.listdir(folder)
    writer.write(sim, None)
    largest = {}
    read = h5py.Dataset.__getitem__

    def spied(self, key):
        out = read(self, key)
        kind = self.name.split("/")[1]
        if kind in ("particles", "fields", "pairs") and np.ndim(out):
            largest[kind] = max(largest.get(kind, 0), len(out))
        return out
    h5py.Dataset.__getitem__ = spied
    try:
        own = Checkpoint(writer.last_path)
        state = own.particles(sim.domain)
        springs = own.pairs(state, sim.domain)[("contacts", "springs")]
        assert largest["particles"] <= state.n_owned and largest["pairs"] <= len(springs[0]), (largest, state.n_owned)
        largest.clear()
        particles.CHUNK_ROWS = 100
        other = Checkpoint(writer.last_path)
        other.n_ranks = 3                      # as if written on three ranks: read by slab
        by_slab = other.particles(sim.domain)
        slab_springs = other.pairs(by_slab, sim.domain)[("contacts", "springs")]
        assert largest["particles"] <= 100 and largest["pairs"] <= 100, largest
    finally:
        h5py.Dataset.__getitem__ = read
    assert np.array_equal(np.sort(state.ids), np.sort(by_slab.ids))
    assert set(springs[0].tolist()) <= set(slab_springs[0].tolist())      # plus the split pairs' other end
    # a file without the rows' starts (written before them): the rank columns are scanned
    older = os.path.join(folder, "older.h5")
    if rank == 0:
        import shutil
        shutil.copy(writer.last_path, older)
        with h5py.File(older, "r+") as f:
            for group in [f["particles"]] + [t for tables in f["pairs"].values() for t in tables.values()]:
                del group.attrs["rank_starts"]
    comm.Barrier()
    scanned = Checkpoint(older)
    again = scanned.particles(sim.domain)
    assert np.array_equal(again.ids, state.ids) and np.array_equal(again.x, state.x)
    assert np.array_equal(scanned.pairs(again, sim.domain)[("contacts", "springs")][1], springs[1])
    mine = sim.state.ids[:sim.state.n_owned]
    assert np.array_equal(np.sort(mine), np.sort(state.ids)) and len(springs[0]) > 0
    total = comm.allreduce(state.n_owned)
    assert total == sim.n_global and 0 < state.n_owned < total
    return f"{total} particles: own rows read on two ranks, the slab in chunks of 100 on another count"


def case_start_file_per_slab(boundary):
    """A particle file on two ranks: an HDF5 file is read by each rank in chunks of
    CHUNK_ROWS rows, keeping only its slab; a CSV file is parsed by the root alone (the
    other rank never holds it) and scattered. Every particle starts on exactly one rank,
    as the file has it."""
    import tempfile
    import pdem.particles as particles
    from conftest import write_state_file
    from pdem.box import Box
    from pdem.simulation import initial_state
    comm = world()[0]
    packed = scene(boundary)
    d = packed.derived
    box = Box(d.box, boundary, d.shear_rate, d.wall_velocity)
    state = initial_state(packed, box)
    folder = comm.bcast(tempfile.mkdtemp() if comm.Get_rank() == 0 else None)
    particles.CHUNK_ROWS = 100
    largest = [0]
    rows_of = particles._hdf5_rows

    def spied(f):                  # every read of the file, by its size
        n, rows = rows_of(f)

        def read(first, stop):
            largest[0] = max(largest[0], stop - first)
            return rows(first, stop)

        def positions(first, stop):
            largest[0] = max(largest[0], stop - first)
            return rows.positions(first, stop)
        read.positions = positions
        return n, read
    particles._hdf5_rows = spied
    order = np.random.default_rng(2).permutation(len(state.radius))
    held = {}
    for fmt in ("h5", "csv"):
        path = os.path.join(folder, f"start.{fmt}")
        if comm.Get_rank() == 0:
            write_state_file(path, state, d.box, order=order)
        comm.Barrier()
        tables = dict(packed.raw)
        tables["particles"] = {"arrangement": "file", "file": path, "density": 1.0}
        tables["box"] = {"boundary": boundary, "size": list(d.box)}
        file_scene = load_scene(text=tomli_w.dumps(tables), comm=comm)
        held[fmt] = file_scene.initial_state.whole is not None
        sim = Simulation(file_scene, make_domain(file_scene))
        n = sim.state.n_owned
        ids = np.concatenate(comm.allgather(sim.state.ids[:n]))
        assert np.array_equal(np.sort(ids), np.arange(len(state.radius))), fmt
        mine = sim.state.ids[:n]
        assert np.array_equal(sim.state.radius[:n], state.radius[mine]), fmt
        assert 0.3 < n / len(state.radius) < 0.7, n           # a slab, not the whole
    assert 0 < largest[0] <= 100, largest[0]
    everyone = comm.allgather(held)
    assert not any(h["h5"] for h in everyone), everyone                   # nobody holds the HDF5 file
    assert everyone[0]["csv"] and not any(h["csv"] for h in everyone[1:]), everyone   # the root parsed the CSV
    return f"{len(state.radius)} particles from HDF5 in reads of <= {largest[0]} rows, CSV parsed once"


def case_snapshot_rows_in_id_order(boundary):
    """A gathered snapshot's rows reach the root in id order one part at a time
    (stream_in_key_order): with dense ids spread over both ranks, every part holds at
    most part_rows rows and comes merged from both, its arrays of mixed widths in one
    buffer; ids clumped at the two ends of their
    range, or all on one rank, come whole and in order in parts of at most part_rows
    (the crowded ranges cut again with the counts summed over the ranks); and a failure on the root
    (a full disk) is raised there once the other rank has sent everything, after which
    the ranks go on together. The snapshots of a run on two ranks are checked against
    one rank's in test_parallel.py."""
    from decomposition.key_order import PART_ROWS
    from pdem.ids import ID_LIMIT
    sim_scene = scene(boundary)
    domain = make_domain(sim_scene)
    comm, size, rank = domain.comm, domain.size, domain.rank
    rng = np.random.default_rng(11)

    def streamed(keys, part_rows, fail_at=None):
        parts = []

        def consume(first, arrays):
            if fail_at is not None and len(parts) == fail_at:
                raise OSError("disk full")
            parts.append((first, arrays))
        # an int8 column between the others: each part travels as one buffer of mixed widths
        domain.stream_in_key_order(keys, (keys, (keys % 3).astype(np.int8), np.column_stack([keys, -keys]).astype(float)),
                                   consume, lambda shapes, dtypes: None, part_rows)
        return parts

    def check(parts, every_key, part_rows=None):
        if rank != 0:
            return
        joined = np.concatenate([p[1][0] for p in parts])
        assert np.array_equal(joined, np.sort(every_key)), "rows lost, repeated or out of id order"
        assert np.array_equal(np.concatenate([p[1][1] for p in parts]), (joined % 3).astype(np.int8))
        assert np.array_equal(np.concatenate([p[1][2] for p in parts])[:, 1], -joined.astype(float))
        assert [p[0] for p in parts] == list(np.cumsum([0] + [len(p[1][0]) for p in parts])[:-1])
        if part_rows is not None:
            assert max(len(p[1][0]) for p in parts) <= part_rows, [len(p[1][0]) for p in parts]

    n = 2000
    dense = rng.permutation(n).astype(np.int64)
    mine = dense[rank::size]
    parts = streamed(mine, 50)
    check(parts, dense, part_rows=50)
    if rank == 0:
        assert len(parts) == n // 50
    whole = streamed(mine, PART_ROWS)        # a part of the default size holds them all
    check(whole, dense)
    if rank == 0:
        assert len(whole) == 1
    clumped = np.concatenate([np.arange(40), ID_LIMIT - 1 - np.arange(40), [ID_LIMIT // 2]]).astype(np.int64)
    check(streamed(clumped[rank::size], 7), clumped, part_rows=7)
    check(streamed(clumped if rank == size - 1 else np.zeros(0, dtype=np.int64), 7), clumped, part_rows=7)
    failed = None
    try:
        streamed(mine, 50, fail_at=3)
    except OSError as err:
        failed = str(err)
    assert (failed == "disk full") == (rank == 0), failed
    assert comm.allreduce(1) == size                 # nothing left in flight: the ranks go on together
    check(streamed(mine, 50), dense, part_rows=50)
    return f"{n} rows in {len(parts)} parts of <= 50, clumped ids and a failure on the root"


def case_blocks_shared_among_ranks(boundary):
    """A random packing's blocks shared among the ranks (SlabDomain.packed_in_blocks):
    every block packed by one rank only, the faces between ranks healed on layers sent
    back and forth, and every rank's particles the ones of its slab in blocked_packing
    on one process, bit for bit: four blocks on three ranks (one packs two and heals
    the face between them itself), two blocks on three (one rank packs none, the two
    others share both faces, one each way). A block that fails on one rank raises its
    scene error on every rank, and so does a face that fails (its layer still goes back,
    so no message is left unmatched), and the ranks go on together."""
    from pdem.errors import SceneError
    from pdem.packing import PackingBlocks, blocked_packing
    comm, size, rank = world()
    walls = boundary == "walls"
    told = []
    for height, blocks_packed in ((70, [[0], [1, 2], [3]]), (34, [[0], [], [1]])):
        sim_scene = scene(boundary, n_diameters=(8, 8, height), volume_fraction=0.58)
        domain = make_domain(sim_scene)
        d = sim_scene.derived
        job = PackingBlocks(sim_scene.diameters, d.box, walls, 1e-3, 5)
        packed, pack = [], job.pack

        def spied(b):
            packed.append(b)
            return pack(b)
        job.pack = spied
        x, radius, ids = domain.packed_in_blocks(job)
        assert job.count == len(np.concatenate(blocks_packed)) and size == 3, (job.count, size)
        assert packed == blocks_packed[rank], (rank, packed)
        wx, wr, wids = blocked_packing(sim_scene.diameters, d.box, walls, 1e-3, 5)
        lo, hi = domain.start_range()
        here = (wx[:, 2] >= lo) & (wx[:, 2] < hi)
        assert np.array_equal(ids, wids[here]) and np.array_equal(radius, wr[here]), rank
        assert np.array_equal(x, wx[here]), f"rank {rank}: positions differ from one process's"
        assert comm.allreduce(len(ids)) == len(sim_scene.diameters)
        told.append(f"{job.count} blocks")

    def raised_everywhere(what):
        try:
            domain.packed_in_blocks(job)
        except SceneError as err:
            assert what in str(err), err
        else:
            raise AssertionError(f"rank {rank}: '{what}' elsewhere went unnoticed")
        assert comm.allreduce(1) == size                 # the ranks go on together

    def fails(b):
        if b == 1:
            raise SceneError("particles.volume_fraction", 0.58, "block 1 did not converge")
        return pack(b)
    job.pack = fails
    raised_everywhere("block 1 did not converge")
    job.pack, heal = pack, job.heal

    def face_fails(k, lower, upper):                 # face 1: rank 0 heals it on rank 2's layer
        if k == 1:
            raise SceneError("particles.volume_fraction", 0.58, "face 1 could not be joined")
        heal(k, lower, upper)
    job.heal = face_fails
    raised_everywhere("face 1 could not be joined")
    return ", ".join(told) + " on 3 ranks as on one, a failed block or face raised on all"


if __name__ == "__main__":
    case, boundary = sys.argv[1], sys.argv[2]
    comm, size, rank = world()
    try:
        message = globals()["case_" + case](boundary)
    except Exception:
        import traceback
        print(f"rank {rank}: {traceback.format_exc()}", file=sys.stderr, flush=True)
        comm.Abort(1)
        sys.exit(1)
    if rank == 0:
        print("ok", message)
