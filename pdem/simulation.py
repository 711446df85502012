"""The step loop: composes the enabled models and times every phase.

Per step: kick + drift (+ wrap) -> neighbour rebuild when the skin is used up
(spatial sort, history carried by id pairs) -> forces -> kick -> diagnostics/output.
The decomposition plugs in at the rebuild (migrate, ghosts) and in the reductions.
"""
import math
import time as _time

import numpy as np

from . import __version__
from .box import Box, wrap_all
from .contacts import collect_history, pair_forces, restore_history, wall_forces
from .diagnostics import sample
from .errors import RunError
from .integrator import kick, kick_drift
from .neighbours import NeighbourList
from .packing import lattice_positions, random_packing
from .particles import ParticleState

PHASES = ("neighbour", "force", "integrate", "diagnostics", "output")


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
    def __init__(self, scene, domain, state=None):
        d = scene.derived
        self.scene, self.domain = scene, domain
        self.box = Box(d.box, scene.box.boundary, d.shear_rate, d.wall_velocity)
        self.walls = scene.box.boundary == "walls"
        self.state = state if state is not None else initial_state(scene, self.box)
        c = scene.contact
        self.k_n, self.k_t = d.k_n, d.k_t
        self.zeta2 = 2.0 * d.damping_ratio
        self.eta_t_ratio = c.tangential_damping_ratio
        self.friction, self.wall_friction = c.friction, d.wall_friction
        self.dt = d.dt
        self.step_count, self.time = 0, 0.0
        self.nlist = NeighbourList(d.box, 2.0 * float(self.state.radius.max()), d.skin)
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
        st, box = self.state, self.box
        saved = collect_history(self.nlist.start, self.nlist.partners, self.hist, st.ids) \
            if self.hist.shape[0] else None
        wrap_all(st.x, st.v, box.lengths, box.periodic_y, box.offset, box.vshift)
        order = self.nlist.build(st.x, st.radius, box.lengths, box.periodic_y, box.offset)
        st.permute(order)
        self.force = np.ascontiguousarray(self.force[order])     # valid until the next force pass
        self.torque = np.ascontiguousarray(self.torque[order])
        if self.walls:
            self.wall_hist = np.ascontiguousarray(self.wall_hist[order])
        if self.hist.shape[0] != len(self.nlist.partners):
            self.hist = np.zeros((len(self.nlist.partners), 3))
        else:
            self.hist[:] = 0.0
        if saved is not None:
            self.lost_history += restore_history(*saved, st.ids, self.nlist.start, self.nlist.partners, self.hist)
        self.disp[:] = 0.0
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
            st.x, st.v, st.omega, st.radius, st.mass, self.nlist.start, self.nlist.partners, self.nlist.images,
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
        st, box, t = self.state, self.box, self.timers
        t0 = _time.perf_counter()
        box.advance(self.dt)
        worst2 = kick_drift(st.x, st.v, st.omega, self.force, self.torque, st.mass, st.inertia, st.n_owned,
                            self.dt, self.disp, self.stream_rate, 0.5 * box.lengths[1])
        t1 = _time.perf_counter()
        self.time_since_build += self.dt
        measure = self.domain.max(self.rebuild_measure(worst2))
        if not measure <= self.nlist.skin:       # NaN included
            if not math.isfinite(measure) or self.time_since_build == self.dt:
                raise RunError(f"unstable at step {self.step_count + 1}: particles moved more than half the "
                               f"neighbour skin in one step; lower integration.time_step (now {self.dt:.3g} s) "
                               "or raise integration.steps_per_contact")
            self.rebuild()
        t2 = _time.perf_counter()
        self.compute_forces(with_stress)
        t3 = _time.perf_counter()
        kick(st.v, st.omega, self.force, self.torque, st.mass, st.inertia, st.n_owned, self.dt)
        t4 = _time.perf_counter()
        t["integrate"] += (t1 - t0) + (t4 - t3)
        t["neighbour"] += t2 - t1
        t["force"] += t3 - t2
        self.step_count += 1
        self.time += self.dt

    def wrapped_owned(self):
        """ids, x, v, omega, radius of the owned particles with x wrapped into the box
        (between rebuilds positions may sit up to half a skin outside)."""
        st, box = self.state, self.box
        n = st.n_owned
        x, v = st.x[:n].copy(), st.v[:n].copy()
        wrap_all(x, v, box.lengths, box.periodic_y, box.offset, box.vshift)
        return st.ids[:n], x, v, st.omega[:n], st.radius[:n]

    # --- driving
    def sample(self):
        t0 = _time.perf_counter()
        row = sample(self)
        self.timers["diagnostics"] += _time.perf_counter() - t0
        return row

    def run(self, steps, writer=None, progress=None):
        """Advance `steps` steps, writing series and snapshots through `writer`."""
        out = self.scene.output
        series_every, snap_every = out.series_interval, out.snapshot_interval
        first, last = self.step_count, self.step_count + steps
        if writer is not None and first == 0 and writer.rows == 0:
            self.write_initial(writer)
        for _ in range(steps):
            upcoming = self.step_count + 1
            sample_now = upcoming % series_every == 0 or upcoming == last
            self.step(with_stress=sample_now)
            if writer is not None and sample_now:
                snap = upcoming == last or (snap_every and upcoming % snap_every == 0)
                self._write(writer, self.sample(), snapshot=snap)
            if progress is not None:
                progress(self.step_count - first)

    def write_initial(self, writer):
        """The step-0 sample and snapshot (compiles the diagnostics)."""
        self._write(writer, self.sample(), snapshot=True)

    def _write(self, writer, row, snapshot):
        t0 = _time.perf_counter()
        writer.append_series(row)
        if snapshot:
            writer.snapshot(self.step_count, self.time, *self.wrapped_owned())
        self.timers["output"] += _time.perf_counter() - t0


def version():
    return __version__
