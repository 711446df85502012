"""The step loop: composes the enabled models and times every phase.

Per step: kick + drift (+ wrap) -> neighbour rebuild when the skin is used up
(spatial sort, history carried by id pairs) -> forces -> kick -> diagnostics/output.
The decomposition plugs in at the rebuild (migrate, ghosts) and in the reductions.
"""
import math
import time as _time

import numpy as np

from .box import Box, wrap_all
from .contacts import collect_history, pair_forces, restore_history, wall_forces
from .diagnostics import sample
from .errors import RunError
from thermal.model import ThermalModel
from .integrator import kick, kick_drift
from .neighbours import NeighbourList
from .packing import lattice_positions, random_packing
from .output import add_virtual_snapshot
from .particles import ParticleState

PHASES = ("neighbour", "force", "integrate", "communicate", "thermal", "diagnostics", "output")


def initial_state(scene, box):
    """Particles of the start state, inside the box, with the initial velocity profile."""
    p, d = scene.particles, scene.derived
    rng = np.random.default_rng([p.seed, 1])    # positions and velocities (sizes: stream 0)
    walls = scene.box.boundary == "walls"
    if p.arrangement == "file":
        f = scene.initial_state
        density = p.density if p.density is not None else (f.density if f.density is not None else d.density)
        state = ParticleState(f.x.copy(), f.v.copy(), f.radius.copy(), density, f.omega, f.ids)
        wrap_all(state.x, state.v, box.lengths, box.periodic_y, 0.0, 0.0)
        return state
    diameters = scene.diameters
    if p.arrangement == "lattice":
        x = lattice_positions(diameters, d.box, walls, rng)
        radius = 0.5 * diameters
    else:
        x, radius = random_packing(diameters, d.box, walls, p.overlap_tolerance, rng)
    v = np.zeros_like(x)
    if p.velocity_fluctuation > 0.0:
        v = rng.normal(0.0, p.velocity_fluctuation, x.shape)
        v -= v.mean(axis=0)
    if scene.shear.initial_profile and d.shear_rate > 0.0:
        v[:, 0] += box.streaming_velocity(x[:, 1])
    return ParticleState(x, v, radius, d.density)


class Simulation:
    """One rank's share of a run: owned particles (+ ghosts after rebuilds)."""

    def __init__(self, scene, domain, state=None):
        d = scene.derived
        self.scene, self.domain = scene, domain
        self.box = Box(d.box, scene.box.boundary, d.shear_rate, d.wall_velocity)
        if hasattr(domain, "attach"):
            domain.attach(self.box)
        self.walls = scene.box.boundary == "walls"
        full = state if state is not None else initial_state(scene, self.box)
        self.n_global = len(full)
        self.state = domain.owned_part(full)
        c = scene.contact
        self.k_n, self.k_t = d.k_n, d.k_t
        self.zeta2 = 2.0 * d.damping_ratio
        self.eta_t_ratio = c.tangential_damping_ratio
        self.friction, self.wall_friction = c.friction, d.wall_friction
        self.dt = d.dt
        self.step_count, self.time = 0, 0.0
        self.nlist = NeighbourList(domain.frame, d.max_diameter, d.skin)
        n = len(self.state)
        self.force = np.zeros((n, 3))
        self.torque = np.zeros((n, 3))
        self.disp = np.zeros((n, 3))
        self.hist = np.zeros((0, 3))
        self.wall_hist = np.zeros((n, 2, 3)) if self.walls else np.zeros((0, 2, 3))
        self.wall_force = np.zeros((2, 3))
        self.contact_stress = np.zeros((3, 3))
        self.n_pair_contacts = self.n_wall_contacts = 0
        self.lost_history = 0
        self.timers = dict.fromkeys(PHASES, 0.0)
        self.balance_every = getattr(domain, "balance_interval", 0)
        self.initial_written = False
        self.rank_snapshots = None      # output.RankSnapshots for per-rank snapshot files
        self.thermal = ThermalModel(scene, self.state.n_owned) if d.thermal is not None else None
        if self.thermal is not None and scene.particles.arrangement == "file" and state is None:
            start = scene.initial_state.temperatures_of(self.state.ids[:self.state.n_owned])
            if start is not None:          # a T column: each particle's start temperature
                self.thermal.T[:] = start[:, None]
                self.thermal.T_surface[:self.state.n_owned] = start
        self.last_balance = 0
        self.offset_at_build = self.build_offset = self.time_since_build = 0.0
        # the flow that neighbours follow: exact for Lees-Edwards, nominal between walls
        self.stream_rate = d.shear_rate if scene.box.boundary != "periodic" else 0.0
        self.rebuild()
        self.rebuild()          # the second one compiles the history transfer too
        self.compute_forces(with_stress=True)
        # compile (or load) the integrator now, not inside the timed loop: dt = 0 is a no-op
        kick_drift(self.state.x, self.state.v, self.state.omega, self.force, self.torque, self.state.mass,
                   self.state.inertia, self.state.n_owned, 0.0, self.disp, 0.0, 0.0)
        kick(self.state.v, self.state.omega, self.force, self.torque, self.state.mass, self.state.inertia,
             self.state.n_owned, 0.0)

    # --- phases
    def rebuild(self):
        """Wrap, (balance,) migrate, sort by cell, exchange ghosts, build the list and
        put every contact spring back on its pair."""
        st, box, domain = self.state, self.box, self.domain
        n = st.n_owned
        if self.hist.shape[0]:
            saved = collect_history(self.nlist.start, self.nlist.partners, self.hist, st.ids)
        else:
            saved = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
        wrap_all(st.x[:n], st.v[:n], box.lengths, box.periodic_y, box.offset, box.vshift)
        t0 = _time.perf_counter()
        if self.balance_every and self.step_count - self.last_balance >= self.balance_every:
            self.last_balance = self.step_count
            cost = (np.ones(n) if self.scene.decomposition.balance_weight == "count"
                    else 1.0 + np.diff(self.nlist.start).astype(np.float64))
            domain.balance(st, cost)
            self.nlist.set_frame(domain.frame)
        extras = {"force": self.force[:n], "torque": self.torque[:n], "disp": self.disp[:n]}
        if self.walls:
            extras["wall_hist"] = self.wall_hist[:n]
        if self.thermal is not None:
            extras.update({"thermal_" + k: v for k, v in self.thermal.carried(n).items()})
        tables = [saved]
        if self.thermal is not None:
            tables += self.thermal.carried_pairs()
        st, extras, tables = domain.migrate(st, extras, tables)
        saved = tables[0]
        if self.thermal is not None:
            self.thermal.adopt_pairs(tables[1:])
        order = self.nlist.sort_order(st.x, st.n_owned)
        st.permute(order)
        extras = {k: np.ascontiguousarray(v[order]) for k, v in extras.items()}
        domain.exchange_ghosts(st)
        self.timers["communicate"] += _time.perf_counter() - t0
        self.state = st
        self.force, self.torque = extras["force"], extras["torque"]   # valid until the next force pass
        self.disp = np.zeros_like(extras["disp"])
        if self.walls:
            self.wall_hist = extras["wall_hist"]
        if self.thermal is not None:
            self.thermal.adopt({k[8:]: v for k, v in extras.items() if k.startswith("thermal_")}, st, domain)
        self.nlist.build(st.x, st.radius, st.n_owned, box.lengths, box.offset)
        if self.hist.shape[0] != len(self.nlist.partners):
            self.hist = np.zeros((len(self.nlist.partners), 3))
        else:
            self.hist[:] = 0.0
        self.lost_history += restore_history(*saved, st.ids, self.nlist.start, self.nlist.partners, self.hist)
        self.time_since_build = 0.0
        self.offset_at_build = box.strain_offset
        self.build_offset = box.offset

    def rebuild_measure(self, worst_disp2):
        """Upper bound of how much closer any two particles got since the rebuild:
        both non-affine displacements plus the affine drift of neighbours, at most
        stream_rate * (cutoff + skin) per unit time (LE images shear with the flow)."""
        affine = self.stream_rate * (self.nlist.cutoff + self.nlist.skin) * self.time_since_build
        return 2.0 * math.sqrt(worst_disp2) + affine

    @property
    def pair_offset(self):
        """Lees-Edwards offset seen by the pair images of the current list: the reduced
        offset at the rebuild plus the shear since (continuous, never re-reduced)."""
        return self.build_offset + (self.box.strain_offset - self.offset_at_build)

    def compute_forces(self, with_stress):
        st, box = self.state, self.box
        self.force[:] = 0.0
        self.torque[:] = 0.0
        if with_stress:
            self.contact_stress[:] = 0.0
            self.wall_force[:] = 0.0
        self.n_pair_contacts = pair_forces(
            st.x, st.v, st.omega, st.radius, st.mass, st.n_owned, self.nlist.start, self.nlist.partners, self.nlist.images,
            self.hist, self.force, self.torque, box.lengths, self.pair_offset, box.vshift,
            self.k_n, self.zeta2, self.k_t, self.eta_t_ratio, self.friction, self.dt,
            self.contact_stress, with_stress)
        if self.walls:
            self.n_wall_contacts = wall_forces(
                st.x, st.v, st.omega, st.radius, st.mass, st.n_owned, self.wall_hist, self.force, self.torque,
                box.lengths[1], box.wall_velocity, self.k_n, self.zeta2, self.k_t, self.eta_t_ratio,
                self.wall_friction, self.dt, self.wall_force if with_stress else np.zeros((2, 3)),
                self.contact_stress, with_stress)

    def step(self, with_stress=False):
        box, t = self.box, self.timers
        st = self.state
        t0 = _time.perf_counter()
        box.advance(self.dt)
        worst2 = kick_drift(st.x, st.v, st.omega, self.force, self.torque, st.mass, st.inertia, st.n_owned,
                            self.dt, self.disp, self.stream_rate, 0.5 * box.lengths[1])
        t1 = _time.perf_counter()
        self.time_since_build += self.dt
        measure = self.domain.max(self.rebuild_measure(worst2))
        t2 = _time.perf_counter()
        comm_before = t["communicate"]
        rebuilt = not measure <= self.nlist.skin  # NaN included
        if rebuilt:
            if not math.isfinite(measure) or self.time_since_build == self.dt:
                raise RunError(f"unstable at step {self.step_count + 1}: particles moved more than half the "
                               f"neighbour skin in one step; lower integration.time_step (now {self.dt:.3g} s) "
                               "or raise integration.steps_per_contact")
            self.rebuild()
            st = self.state
        else:
            self.domain.update_ghosts(st)
        t3 = _time.perf_counter()
        self.compute_forces(with_stress)
        t4 = _time.perf_counter()
        kick(st.v, st.omega, self.force, self.torque, st.mass, st.inertia, st.n_owned, self.dt)
        t5 = _time.perf_counter()
        t["integrate"] += (t1 - t0) + (t5 - t4)
        t["communicate"] += t2 - t1                       # the rebuild check's reduction
        if rebuilt:
            t["neighbour"] += (t3 - t2) - (t["communicate"] - comm_before - (t2 - t1))
        else:
            t["communicate"] += t3 - t2                   # the ghost update
        t["force"] += t4 - t3
        self.step_count += 1
        self.time += self.dt
        if self.thermal is not None and self.step_count % self.thermal.interval == 0:
            t6 = _time.perf_counter()
            self.thermal.step(self)
            t["thermal"] += _time.perf_counter() - t6

    def wrapped_owned(self):
        """ids, x, v, omega, radius of the owned particles with x wrapped into the box
        (between rebuilds positions may sit up to half a skin outside)."""
        st, box = self.state, self.box
        n = st.n_owned
        x, v = st.x[:n].copy(), st.v[:n].copy()
        wrap_all(x, v, box.lengths, box.periodic_y, box.offset, box.vshift)
        return st.ids[:n], x, v, st.omega[:n], st.radius[:n]

    def snapshot_fields(self):
        ids, x, v, omega, radius = self.wrapped_owned()
        fields = {"id": ids, "x": x, "v": v, "omega": omega, "radius": radius}
        if self.thermal is not None:
            fields.update(self.thermal.snapshot_fields(self.state))
        return fields

    # --- driving
    def sample(self):
        t0 = _time.perf_counter()
        row = sample(self)
        self.timers["diagnostics"] += _time.perf_counter() - t0
        return row

    def run(self, steps, writer=None, progress=None, record=None):
        """Advance `steps` steps. With `record` (default: when a writer is given) every
        rank samples the series and snapshots; the root's `writer` stores them."""
        record = writer is not None if record is None else record
        out = self.scene.output
        series_every, snap_every = out.series_interval, out.snapshot_interval
        first, last = self.step_count, self.step_count + steps
        if record and first == 0 and not self.initial_written:
            self.write_initial(writer)
        for _ in range(steps):
            upcoming = self.step_count + 1
            sample_now = upcoming % series_every == 0 or upcoming == last
            self.step(with_stress=sample_now)
            if record and sample_now:
                snap = upcoming == last or (snap_every and upcoming % snap_every == 0)
                self._write(writer, snapshot=snap)
            if progress is not None:
                progress(self.step_count - first)

    def write_initial(self, writer):
        """The step-0 sample and snapshot (compiles the diagnostics); every rank calls it."""
        self.initial_written = True
        self._write(writer, snapshot=True)

    def _write(self, writer, snapshot):
        row = self.sample()
        t0 = _time.perf_counter()
        if writer is not None:
            writer.append_series(row)
        if snapshot:
            fields = self.snapshot_fields()
            if self.rank_snapshots is None:
                gathered = self.domain.gather(tuple(fields.values()))
                if writer is not None:
                    writer.snapshot(self.step_count, self.time, dict(zip(fields, gathered)))
            else:
                self.rank_snapshots.write(self.step_count, self.time, fields)
                counts = self.domain.gather((np.array([len(fields["id"])]),))
                if writer is not None:
                    add_virtual_snapshot(writer, self.step_count, self.time, counts[0], writer.path, fields)
        self.timers["output"] += _time.perf_counter() - t0

