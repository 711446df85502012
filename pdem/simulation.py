"""The step loop: composes the enabled models and times every phase.

Per step: kick + drift -> one reduction (rebuild check, health guard, checkpoint and
stop requests) -> neighbour rebuild when the skin is used up (wrap, migrate, sort,
ghosts, list; every model adopts its declared state in the new layout) or a ghost
update -> forces (each model's hook) -> kick -> each model's step hook (thermal,
radiation inside it) -> diagnostics/output -> checkpoint when due.
The decomposition plugs in at the rebuild (migrate, ghosts) and in the reductions.
"""
import math
import time as _time

import numpy as np

from .box import Box, wrap_all
from . import faults
from .contacts import NEAR_BUILD, NEAR_OFF, NEAR_SHORTEST, NEAR_USE, ROWS_WITH_GHOSTS, ROWS_WITHOUT_GHOSTS, ContactHistory, Walls
from .diagnostics import sample
from .errors import RunError, SceneError
from .health import CHECKPOINT, MEASURE, NEAR, STOP, Health
from .integrator import kick, kick_drift
from .models import Declared, Model, Timers
from .neighbours import NeighbourList
from .packing import PackingBlocks, block_faces, block_ranges, blocked_packing, lattice_positions, random_packing
from .output import add_virtual_snapshot, write_snapshot_in_id_order
from .particles import ParticleState, listing, overlap_message, overlapping_pairs
from radiation.model import RadiationModel
from thermal.model import ThermalModel

PHASES = ("neighbour", "force", "integrate", "communicate", "thermal", "radiation", "diagnostics", "output",
          "checkpoint")


def initial_state(scene, box, z_range=None, shared_blocks=None):
    """Particles of the start state, inside the box, with the initial velocity profile.
    z_range = (lo, hi): only those with lo <= z < hi; a lattice, and a random packing
    too large for one generation block, are then built only where they lie
    (pdem.packing.lattice_positions, blocked_packing: memory O(N/K), the same particles
    for any number of ranks). shared_blocks (with z_range: the ranks' domain's
    packed_in_blocks): such a packing's blocks are shared among the ranks instead, each
    packed once, and z_range must be this rank's slab."""
    p, d = scene.particles, scene.derived
    rng = np.random.default_rng([p.seed, 1])    # positions and velocities (sizes: stream 0)
    walls = scene.box.boundary == "walls"
    if p.arrangement == "file":
        state = file_particles(scene, scene.initial_state.slab(box))
        return state if z_range is None else _within(state, z_range)
    diameters = scene.diameters
    faces = block_faces(d.box[2], float(diameters.max()))
    ids = None
    if p.arrangement == "lattice":
        x, ids, ranges = lattice_positions(diameters, d.box, walls, p.seed, z_range)
        radius = 0.5 * diameters[ids]
        stream = 4                   # velocities per z plane of sites
    elif len(faces) > 2:
        if shared_blocks is not None and z_range is not None:
            x, radius, ids = shared_blocks(PackingBlocks(diameters, d.box, walls, p.overlap_tolerance, p.seed))
        else:
            x, radius, ids = blocked_packing(diameters, d.box, walls, p.overlap_tolerance, p.seed, z_range)
        ranges, stream = block_ranges(diameters, faces), 2    # per generation block
    else:
        x, radius = random_packing(diameters, d.box, walls, p.overlap_tolerance, rng)
    v = np.zeros_like(x)
    if p.velocity_fluctuation > 0.0:
        if ids is None:
            v = rng.normal(0.0, p.velocity_fluctuation, x.shape)
            v -= v.mean(axis=0)
        else:                        # per block or plane, from its own stream: the same for any z_range
            block = np.searchsorted(ranges, ids, side="right") - 1
            for b in np.unique(block):
                drawn = np.random.default_rng([p.seed, stream, b]).normal(0.0, p.velocity_fluctuation,
                                                                         (ranges[b + 1] - ranges[b], 3))
                drawn -= drawn.mean(axis=0)
                mine = block == b
                v[mine] = drawn[ids[mine] - ranges[b]]
    if scene.shear.initial_profile and d.shear_rate > 0.0:
        v[:, 0] += box.streaming_velocity(x[:, 1])
    state = ParticleState(x, v, radius, d.density, ids=ids)
    return state if z_range is None or ids is not None else _within(state, z_range)


def file_particles(scene, piece):
    """The particles of a piece of the start-state file (pdem.particles.FileState)."""
    p, d = scene.particles, scene.derived
    density = p.density if p.density is not None else (piece.density if piece.density is not None else d.density)
    return ParticleState(piece.x, piece.v, piece.radius, density, piece.omega, piece.ids)


def file_slab(scene, box, domain):
    """This rank's rows of the start-state file: an HDF5 file read chunk by chunk by every
    rank (hyperslabs, keeping its own rows), a text file parsed once and scattered."""
    start = scene.initial_state
    if start.hdf5:
        return start.slab(box, domain.owns)
    whole = start.slab(box) if start.whole is not None else None
    return domain.scatter_owned(whole)


def _within(state, z_range):
    z = state.x[:, 2]
    return ParticleState.from_fields(state.fields((z >= z_range[0]) & (z < z_range[1])))


class Simulation:
    """One rank's share of a run: owned particles (+ ghosts after rebuilds), the enabled
    models, and the clocks. `checkpoint` (pdem.checkpoint.Checkpoint): continue that run."""

    def __init__(self, scene, domain, state=None, checkpoint=None):
        d = scene.derived
        self.scene, self.domain = scene, domain
        self.box = Box(d.box, scene.box.boundary, d.shear_rate, d.wall_velocity)
        if hasattr(domain, "attach"):
            domain.attach(self.box)
        self.walls = scene.box.boundary == "walls"
        self.k_n, self.k_t = d.k_n, d.k_t
        self.dt = d.dt
        self.step_count, self.time = 0, 0.0
        self.nlist = NeighbourList(domain.frame, d.max_diameter, d.skin)
        self.timers = Timers(PHASES)
        self.balance_every = getattr(domain, "balance_interval", 0)
        self.initial_written = False
        self.rank_snapshots = None      # output.RankSnapshots for per-rank snapshot files
        self.checkpointer = None        # checkpoint.Checkpointer: interval, wall clock, signals
        self.requested = (False, 0)     # (checkpoint, stop signal) agreed in the last step
        self.kick_pending = False       # the last step left its closing half-kick to the next (step)
        self.health = Health(scene)
        self.fault = faults.from_environment()
        self.last_balance = 0
        self._compute_at_balance = 0.0      # compute seconds at the last balance (balance_weight = "time")
        self.offset_at_build = self.build_offset = self.time_since_build = 0.0
        # the flow that neighbours follow: exact for Lees-Edwards, nominal between walls
        self.stream_rate = d.shear_rate if scene.box.boundary != "periodic" else 0.0
        self.checking_start = False     # a file's start state: pairs and ids checked at the first rebuild
        start_temperature = None
        if checkpoint is None and state is None and scene.particles.arrangement == "file":
            piece = file_slab(scene, self.box, domain)
            self.state, start_temperature = file_particles(scene, piece), piece.temperature
            self.n_global, self.checking_start = d.n_particles, True
        elif checkpoint is None:
            # a rank builds only its slab of a generated start state (see initial_state)
            full = state if state is not None else initial_state(scene, self.box, domain.start_range(),
                                                                  getattr(domain, "packed_in_blocks", None))
            self.n_global = len(full) if state is not None else d.n_particles
            self.state = domain.owned_part(full)
        else:
            self.n_global = checkpoint.n_particles
            self.state = checkpoint.particles(domain)
        n = len(self.state)
        self.force, self.torque, self.disp = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        self.disp_at_near = np.zeros((n, 3))     # disp when the contacts' near list was made
        self.time_since_near = 0.0
        self.near_mode = NEAR_OFF            # how this step's force pass uses the contacts' near list
        self.near_due = True                 # the next step makes the near list afresh
        self.near_made_at = None             # the step count when it was made (None: not in use)
        # the models, in the order their hooks run
        self.contacts = ContactHistory(self)
        self.wall_model = Walls(self) if self.walls else None
        self.thermal = ThermalModel(scene, n) if d.thermal is not None else None
        self.radiation = RadiationModel(scene, self.thermal) if scene.radiation.model != "none" else None
        self.models = [m for m in (self.contacts, self.wall_model, self.thermal, self.radiation) if m is not None]
        self.contact_models = [m for m in (self.contacts, self.wall_model) if m is not None]
        self.stepping_models = [m for m in self.models if type(m).after_step is not Model.after_step]
        if checkpoint is None:
            if self.thermal is not None:
                self.thermal.start_profile(self.state.x[:self.state.n_owned, 1])
            if self.thermal is not None and start_temperature is not None:
                # a T column: each particle's start temperature (rows as the state's)
                self.thermal.T[:] = start_temperature[:, None]
                self.thermal.T_surface[:self.state.n_owned] = start_temperature
            self.rebuild()
            self.rebuild()          # the second one compiles the history transfer too
            self.compute_forces(with_stress=True)
        else:
            self._resume(checkpoint)
        # compile (or load) the integrator now, not inside the timed loop: dt = 0 is a no-op
        st = self.state
        kick_drift(st.x, st.v, st.omega, self.force, self.torque, st.mass, st.inertia, 0, 0.0, 0.0, self.disp,
                   self.disp_at_near, 0.0, 0.0)
        kick(st.v, st.omega, self.force, self.torque, st.mass, st.inertia, 0, 0.0)

    # --- declared state
    def declarations(self):
        """{name: Declared} of everything this rank's run state holds: the motion (forces,
        clocks), the decomposition (slab faces) and every enabled model."""
        n = self.state.n_owned
        box = self.box
        motion = Declared(
            fields={"force": self.force[:n], "torque": self.torque[:n]},
            scalars={"step": self.step_count, "time": self.time, "strain_offset": box.strain_offset,
                     "time_since_build": self.time_since_build, "offset_at_build": self.offset_at_build,
                     "build_offset": self.build_offset, "builds": self.nlist.builds,
                     "last_balance": self.last_balance, "initial_written": int(self.initial_written)})
        out = {"motion": motion, "decomposition": self.domain.declare()}
        for model in self.models:
            out[model.name] = model.declare(self)
        return out

    def _resume(self, checkpoint):
        """The layout of the checkpoint's step on this rank: the scalars, then the
        declared fields and tables through the second half of a rebuild."""
        m = checkpoint.scalars("motion")
        self.step_count, self.time = int(m["step"]), float(m["time"])
        self.box.strain_offset = float(m["strain_offset"])
        self.last_balance = int(m["last_balance"])
        self.initial_written = bool(m["initial_written"])
        self.domain.restore(checkpoint.scalars("decomposition"), checkpoint.accumulators("decomposition", self.domain))
        self.nlist.set_frame(self.domain.frame)
        for model in self.models:
            model.restore(checkpoint.scalars(model.name), checkpoint.accumulators(model.name, self.domain))
        fields, pairs = checkpoint.fields(), checkpoint.pairs(self.state, self.domain)
        self.rebuild(carried=(self.state, fields, pairs))
        # the checkpoint was written right after a rebuild: its clocks, not this one's
        self.time_since_build = float(m["time_since_build"])
        self.offset_at_build, self.build_offset = float(m["offset_at_build"]), float(m["build_offset"])
        self.nlist.builds = int(m["builds"])

    # --- phases
    def rebuild(self, carried=None):
        """Wrap, (balance,) migrate, sort by cell, exchange ghosts, build the list and
        let every model adopt its declared state in the new layout. `carried`: (state,
        fields, pairs) already on their ranks (a restart) instead of this rank's."""
        t0 = _time.perf_counter()
        domain = self.domain
        if carried is None:
            st, box = self.state, self.box
            n = st.n_owned
            declared = {model.name: model.declare(self) for model in self.models}
            wrap_all(st.x[:n], st.v[:n], box.lengths, box.periodic_y, box.offset, box.vshift)
            t0 = _time.perf_counter()
            if self.balance_every and self.step_count - self.last_balance >= self.balance_every:
                self.last_balance = self.step_count
                domain.balance(st, self.balance_cost(n))
                self.nlist.set_frame(domain.frame)
            fields = {("motion", "force"): self.force[:n], ("motion", "torque"): self.torque[:n]}
            pairs = {}
            for name, dcl in declared.items():
                fields.update({(name, key): value for key, value in dcl.fields.items()})
                pairs.update({(name, key): value for key, value in dcl.pairs.items()})
            st, fields, pairs = domain.migrate(st, fields, pairs)
        else:
            st, fields, pairs = carried
        # cell order, with the rows the ghost update sends grouped at the ends (slabs)
        order = domain.order_for_ghosts(st.x, st.n_owned, self.nlist.sort_order(st.x, st.n_owned))
        st.permute(order)
        fields = {k: np.ascontiguousarray(v[order]) for k, v in fields.items()}
        domain.exchange_ghosts(st)
        self.timers["communicate"] += _time.perf_counter() - t0
        self.state = st
        if self.checking_start:
            self.check_start_file()
        n = st.n_owned
        self.force, self.torque = fields[("motion", "force")], fields[("motion", "torque")]   # until the next force pass
        self.disp = np.zeros_like(self.force)
        self.disp_at_near = np.zeros_like(self.force)
        self.near_due = True          # the list's pairs changed: the next step's pass makes the near list
        self.nlist.build(st.x, st.radius, n, self.box.lengths, self.box.offset)
        for model in self.models:
            own = {key: value for (name, key), value in fields.items() if name == model.name}
            for key in model.ghost_fields:          # ghost copies from their owners
                full = np.empty((len(st.radius),) + own[key].shape[1:])
                full[:n] = own[key]
                domain.update_ghost_values(full)
                own[key] = full
            model.adopt(self, own, {key: value for (name, key), value in pairs.items() if name == model.name})
        self.time_since_build = 0.0
        self.offset_at_build = self.box.strain_offset
        self.build_offset = self.box.offset

    def check_start_file(self):
        """A start state from a file, once its slabs and ghosts are in place and before
        any model sees it: ids repeated anywhere in the file, pairs overlapping beyond the
        tolerance (each counted by the rank owning its smaller id). The same SceneError,
        naming particles.file, on every rank."""
        self.checking_start = False
        p, st, domain = self.scene.particles, self.state, self.domain
        repeated = domain.repeated_ids(st.ids[:st.n_owned])
        if len(repeated):
            raise SceneError("particles.file", p.file, f"particle ids must be unique; repeated: {listing(repeated)}")
        counted = np.arange(len(st.radius)) < st.n_owned
        found = overlapping_pairs(st.x, st.radius, st.ids, counted, self.box.lengths, domain.frame.periodic,
                                  p.overlap_tolerance)
        everyone = domain.gather_objects(found)
        problem = domain.broadcast(overlap_message(everyone, p.overlap_tolerance, self.scene.box.boundary == "lees_edwards")
                                   if domain.is_root else None)
        if problem:
            raise SceneError("particles.file", p.file, problem)

    COMPUTE_PHASES = ("force", "integrate", "neighbour", "thermal", "radiation")

    def balance_cost(self, n):
        """Cost of each owned particle for domain.balance. time: this rank's compute
        seconds (waits excluded) since the last balance spread evenly over its
        particles, so a rank on a slower or busier core gets a thinner slab (LAMMPS'
        `balance weight time`); count until there is a time to go by."""
        weight = self.scene.decomposition.balance_weight
        if weight == "pairs":
            return 1.0 + np.diff(self.nlist.start).astype(np.float64)
        if weight == "time":
            spent = sum(self.timers[k] for k in self.COMPUTE_PHASES)
            since, self._compute_at_balance = spent - self._compute_at_balance, spent
            if since > 0.0 and n:
                return np.full(n, since / n)
        return np.ones(n)

    def rebuild_measure(self, worst_disp2, since=None):
        """Upper bound of how much closer any two particles got since the rebuild (or
        `since` seconds, over displacements accumulated as long): both non-affine
        displacements plus the affine drift of neighbours, at most stream_rate * (cutoff
        + skin) per unit time (LE images shear with the flow)."""
        since = self.time_since_build if since is None else since
        affine = self.stream_rate * (self.nlist.cutoff + self.nlist.skin) * since
        return 2.0 * math.sqrt(worst_disp2) + affine

    def near_mode_of_step(self, rebuilt, near_measure):
        """The contacts' near list for this step's pass: the listed pairs whose surfaces
        were within its margin when it was made (ContactHistory.near_margin), walked
        instead of the whole list while no pair can have closed that margin since
        (near_measure, reduced over ranks like the rebuild's: a pair with a ghost is
        bounded by its owner's displacement too); else made afresh by this pass, its
        displacements counted from now, on every rank at the same step (the measure and
        the rebuild are reduced). A rebuild's own pass walks the whole list: the ghosts'
        rows change with it, and the next pass makes the near list. The same decision on
        every rank: it reads only reduced values and step counts."""
        if rebuilt:
            self.near_due = True
            return NEAR_OFF
        if near_measure <= self.contacts.near_margin and not self.near_due:
            return NEAR_USE if self.near_made_at is not None else NEAR_OFF
        # a list that lasted fewer than NEAR_SHORTEST steps costs more to make than it
        # saves: the whole list until the next rebuild (which tries again)
        if not self.near_due and (self.near_made_at is None
                                  or self.step_count - self.near_made_at < NEAR_SHORTEST):
            self.near_made_at = None
            return NEAR_OFF
        self.near_due = False
        self.near_made_at = self.step_count
        self.disp_at_near[:] = self.disp
        self.time_since_near = 0.0
        return NEAR_BUILD

    @property
    def pair_offset(self):
        """Lees-Edwards offset seen by the pair images of the current list: the reduced
        offset at the rebuild plus the shear since (continuous, never re-reduced)."""
        return self.build_offset + (self.box.strain_offset - self.offset_at_build)

    def compute_forces(self, with_stress, ghosts_travelling=False, cleared=False):
        """ghosts_travelling: the ghosts' update was posted (domain.begin_ghost_update);
        the rows without a ghost partner are computed while it travels, then the rest.
        cleared: force and torque are zero already (kick_drift leaves them so)."""
        if not cleared:
            self.force[:] = 0.0
            self.torque[:] = 0.0
        split = ghosts_travelling and self.state.n_owned < len(self.state.radius)
        if not split:
            for model in self.contact_models:
                model.forces(self, with_stress)
            if ghosts_travelling:    # no ghosts arrive here, but what this rank sent must complete
                t0 = _time.perf_counter()
                self.domain.finish_ghost_update(self.state)
                self.ghost_wait = _time.perf_counter() - t0
            return
        for model in self.contact_models:
            model.forces(self, with_stress, ROWS_WITHOUT_GHOSTS)
        t0 = _time.perf_counter()
        self.domain.finish_ghost_update(self.state)
        self.ghost_wait = _time.perf_counter() - t0
        for model in self.contact_models:
            model.forces(self, with_stress, ROWS_WITH_GHOSTS)

    def step(self, with_stress=False, defer_kick=False):
        """One velocity Verlet step. defer_kick: leave the closing half-kick to the next
        step's opening one (one pass over the arrays for both; run() asks it of steps
        nothing observes); velocities stay half a kick behind until the next step or
        synchronise_velocities()."""
        box, t = self.box, self.timers
        st = self.state
        if self.fault is not None:
            self.fault.before_step(self)
        t0 = _time.perf_counter()
        box.advance(self.dt)
        opening = self.dt if self.kick_pending else 0.5 * self.dt
        self.kick_pending = False
        worst2, worst_near2, probe = kick_drift(st.x, st.v, st.omega, self.force, self.torque, st.mass, st.inertia,
                                                st.n_owned, self.dt, opening, self.disp, self.disp_at_near,
                                                self.stream_rate, 0.5 * box.lengths[1])
        t1 = _time.perf_counter()
        self.time_since_build += self.dt
        self.time_since_near += self.dt
        measure = self.rebuild_measure(worst2) if math.isfinite(probe) else math.inf
        self.domain.begin_ghost_update(st)          # travels during the reduction and the owned pairs' forces
        requests = self.checkpointer.requests() if self.checkpointer is not None else (0.0, 0.0)
        reduced = self.health.reduce(self, measure, requests, self.rebuild_measure(worst_near2, self.time_since_near))
        self.requested = reduced[CHECKPOINT] > 0.0, int(reduced[STOP])     # STOP: the signal number
        t2 = _time.perf_counter()
        measure = reduced[MEASURE]
        rebuilt = not measure <= self.nlist.skin
        if rebuilt or self.health.broken(reduced):
            self.domain.finish_ghost_update(st)         # no request outlives its buffers
        if self.health.broken(reduced):
            self.health.fail(self, reduced)
        comm_before = t["communicate"]
        if rebuilt:
            if self.time_since_build == self.dt:
                raise RunError(f"unstable at step {self.step_count + 1}: particles moved more than half the "
                               f"neighbour skin in one step; lower integration.time_step (now {self.dt:.3g} s) "
                               "or raise integration.steps_per_contact", collective=True)
            self.rebuild()
            st = self.state
        t3 = _time.perf_counter()
        self.ghost_wait = 0.0
        self.near_mode = self.near_mode_of_step(rebuilt, reduced[NEAR])
        try:
            self.compute_forces(with_stress, ghosts_travelling=not rebuilt, cleared=True)
        finally:
            self.near_mode = NEAR_OFF        # any other pass (a model's, a test's) walks the whole list
        t4 = _time.perf_counter()
        self.step_count += 1
        self.time += self.dt
        # the stepping models (the thermal step) take the pass's results while they are in
        # cache: before the closing half-kick, which changes only velocities (lumped every
        # step: faster in each of seven pairs of runs, by 5 to 55 %)
        for model in self.stepping_models:
            with t.phase(model.phase):
                model.after_step(self)
        t5 = _time.perf_counter()
        if defer_kick:
            self.kick_pending = True
        else:
            kick(st.v, st.omega, self.force, self.torque, st.mass, st.inertia, st.n_owned, self.dt)
        t6 = _time.perf_counter()
        t["integrate"] += (t1 - t0) + (t6 - t5)
        t["communicate"] += t2 - t1                       # the step's one reduction
        if rebuilt:
            t["neighbour"] += (t3 - t2) - (t["communicate"] - comm_before - (t2 - t1))
        t["communicate"] += self.ghost_wait               # what the ghost update was not hidden by
        t["force"] += t4 - t3 - self.ghost_wait

    def wrapped_owned(self):
        """ids, x, v, omega, radius of the owned particles with x wrapped into the box
        (between rebuilds positions may sit outside: half a skin off the flow, and along x
        in a sheared box as far as the flow carries them)."""
        st, box = self.state, self.box
        n = st.n_owned
        x, v = st.x[:n].copy(), st.v[:n].copy()
        wrap_all(x, v, box.lengths, box.periodic_y, box.offset, box.vshift)
        return st.ids[:n], x, v, st.omega[:n], st.radius[:n]

    def snapshot_fields(self):
        ids, x, v, omega, radius = self.wrapped_owned()
        fields = {"id": ids, "x": x, "v": v, "omega": omega, "radius": radius}
        for model in self.models:
            fields.update(model.snapshot_fields(self))
        return fields

    # --- driving
    def sample(self):
        t0 = _time.perf_counter()
        row = sample(self)
        self.timers["diagnostics"] += _time.perf_counter() - t0
        return row

    def run(self, steps, writer=None, progress=None, record=None):
        """Advance `steps` steps. With `record` (default: when a writer is given) every
        rank samples the series and snapshots; the root's `writer` stores them. With a
        checkpointer, checkpoints are written when due; a stop request (a signal)
        writes one and raises checkpoint.Stopped."""
        record = writer is not None if record is None else record
        out = self.scene.output
        series_every, snap_every = out.series_interval, out.snapshot_interval
        first, last = self.step_count, self.step_count + steps
        if record and first == 0 and not self.initial_written:
            self.write_initial(writer)
        try:
            for _ in range(steps):
                upcoming = self.step_count + 1
                sample_now = upcoming % series_every == 0 or upcoming == last
                # a step whose velocities nothing reads leaves its closing half-kick to the next
                self.step(with_stress=sample_now, defer_kick=not sample_now)
                if record and sample_now:
                    snap = upcoming == last or (snap_every and upcoming % snap_every == 0)
                    self._write(writer, snapshot=snap)
                if self.checkpointer is not None and upcoming != last and self.checkpointer.due(self):
                    self.synchronise_velocities()
                    with self.timers.phase("checkpoint"):
                        self.checkpointer.write_due(self, writer)
                if progress is not None:
                    progress(self.step_count - first)
        finally:
            self.synchronise_velocities()

    def synchronise_velocities(self):
        """The closing half-kick a deferred step left pending (see step), if any."""
        if self.kick_pending:
            st = self.state
            t0 = _time.perf_counter()
            kick(st.v, st.omega, self.force, self.torque, st.mass, st.inertia, st.n_owned, self.dt)
            self.kick_pending = False
            self.timers["integrate"] += _time.perf_counter() - t0

    def write_initial(self, writer):
        """The step-0 sample and snapshot (compiles the diagnostics); every rank calls it."""
        self.initial_written = True
        self._write(writer, snapshot=True)

    def _write(self, writer, snapshot):
        row = self.sample()
        t0 = _time.perf_counter()
        if writer is not None:
            writer.append_series(row)
        if snapshot and getattr(writer, "keeps_snapshots", True):     # an in-memory series keeps none
            fields = self.snapshot_fields()
            if self.rank_snapshots is None:
                write_snapshot_in_id_order(self.domain, writer, self.step_count, self.time, fields)
            else:
                self.rank_snapshots.write(self.step_count, self.time, fields)
                counts = self.domain.gather((np.array([len(fields["id"])]),))
                if writer is not None:
                    add_virtual_snapshot(writer, self.step_count, self.time, counts[0], writer.path, fields)
        self.timers["output"] += _time.perf_counter() - t0
