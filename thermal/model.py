"""The thermal model of a run: per-particle shell temperatures, one thermal step every
`interval` DEM steps, the energy budget and the flux diagnostics (3.9-3.15, 4.9-4.13).
Arrays only; the decomposition moves temperatures with their particles and sends
ghost surface temperatures through the `domain` it is given."""
import math

import numpy as np

from pdem.box import image_shifts
from pdem.errors import RunError
from pdem.models import Declared, Model

from .kernels import (advance_lumped, advance_shells, contact_heat, hold_codes, hold_regions, lumped_factors, rows_near_regions, shell_energy,
                      shell_factors, volume_mean, wall_heat)
from .setup import nusselt

_NONE = np.empty(0)     # an optional array of the kernels, not given
# advance_lumped's held regions when there are none
_NO_HELD = (np.zeros(0, dtype=np.uint8), np.zeros(0, dtype=np.int64), np.zeros((0, 3)), 1.0, 0.0, 0.0, 0.0)
_NO_SHELL_TABLE = np.empty((0, 1, 4))     # lumped: no shells to eliminate


class ThermalModel(Model):
    """Shell temperatures of every particle; a heat source such as radiation attaches
    itself (`attach`) and is asked for its rates at each thermal step."""
    name = phase = "thermal"
    ghost_fields = ("T_surface",)

    def __init__(self, scene, n_owned):
        th = scene.derived.thermal
        self.th = th
        self.model = scene.thermal.model
        self.shells = th.shells
        self.lam, self.cp = th.conductivity, th.heat_capacity
        self.interval, self.dt = th.interval, th.dt
        self.steps_per_contact = scene.integration.steps_per_contact
        self.radiation = None        # the stiff heat source (radiation.model.RadiationModel), if enabled
        self.walls = scene.box.boundary == "walls"
        self.height = scene.derived.box[1]
        # sizes drawn from a continuous distribution (or alpha following the bed) share no
        # shell factors: those runs skip looking for classes (a sort per layout)
        self.may_share = (th.nusselt != "gunn" and (scene.particles.arrangement == "file"
                          or scene.particles.size_distribution in ("monodisperse", "discrete")))
        # shells-major (shells x n), what the kernels run across particles; `T` is its
        # particle-major view (n x shells) for everything else
        self.T_shells = np.full((self.shells, n_owned), th.initial)
        self.T_surface = np.full(n_owned, th.initial)     # owned, then ghosts after exchanges
        self.flux_cond = np.zeros(3)
        self.transferred = 0.0       # energy given to the fluid since the start [J]
        self.boundary = 0.0          # energy from walls and held regions since the start [J]
        self.steps = 0
        self._cache = {}
        self._contact = None         # (q, conductance) the force pass filled for this step
        self._contact_dirty = False  # the buffers hold a pass no thermal step used
        self.q_trans_local = 0.0
        self.energy0 = None
        self.bins = scene.output.profile_bins
        self._limits = np.zeros(2)     # the coupling limits of the step (advance_shells fills them)

    def attach(self, source):
        self.radiation = source

    @property
    def T(self):
        """Shell temperatures per owned particle (n x shells; a view: writes go through)."""
        return self.T_shells.T

    @T.setter
    def T(self, value):
        self.T_shells = np.ascontiguousarray(np.asarray(value, dtype=np.float64).T)

    def start_profile(self, y):
        """initial_profile = linear: T from bottom to top temperature across y, held at the
        ends within the fixed regions (the conduction profile of the bed)."""
        th = self.th
        if th.initial_profile != "linear":
            return
        span = self.height - 2 * th.region
        frac = np.clip((y - th.region) / span, 0.0, 1.0)
        start = th.bottom + (th.top - th.bottom) * frac
        self.T[:] = start[:, None]
        self.T_surface[:len(start)] = start

    # ----- declared state
    def declare(self, sim):
        n = sim.state.n_owned
        energy0 = math.nan if self.energy0 is None else self.energy0
        return Declared(fields={"T": np.ascontiguousarray(self.T[:n]), "T_surface": self.T_surface[:n]},
                        scalars={"steps": self.steps},
                        accumulators={"transferred": self.transferred, "boundary": self.boundary,
                                      "energy0": energy0, "flux_cond": self.flux_cond,
                                      "q_trans": self.q_trans_local})

    def restore(self, scalars, accumulators):
        self.steps = int(scalars["steps"])
        a = accumulators
        self.transferred, self.boundary = float(a["transferred"]), float(a["boundary"])
        self.energy0 = None if math.isnan(a["energy0"]) else float(a["energy0"])
        self.flux_cond = np.array(a["flux_cond"], dtype=np.float64)
        self.q_trans_local = float(a["q_trans"])

    def adopt(self, sim, fields, pairs):
        self._cache = {}                       # per-particle constants follow the new layout
        self.T = fields["T"]
        self.T_surface = np.ascontiguousarray(fields["T_surface"])     # owned and ghosts
        if self.th.region:     # the rows that can reach a held region before the next rebuild
            self.region_rows = rows_near_regions(sim.state.x, sim.state.n_owned, self.height,
                                                 self.th.region + sim.nlist.skin)
            if self.shells == 1:   # no centre moves half a skin in y between rebuilds (the flow streams along x)
                self.hold = hold_codes(sim.state.x, self.region_rows, sim.state.n_owned, self.height,
                                       self.th.region, 0.5 * sim.nlist.skin)

    def after_step(self, sim):
        if sim.step_count % self.interval == 0:
            self.step(sim)

    def region_bounds(self):
        """Region B in y for the flux average (all of the box between walls)."""
        return (self.th.region, self.height - self.th.region) if not self.walls else (-1.0, 2 * self.height)

    def contact_heat_targets(self, sim, sampled=False):
        """Called by the force pass: when the step it belongs to ends with a thermal step,
        or is sampled (the conductive flux over region B is the sampled step's, like the
        stress), the arrays it adds contact conduction to (T_surface, (lambda, height,
        b_lo, b_hi), q, conductance, flux), zeroed (the flux only when sampled); otherwise
        None. Ghost surface temperatures are current: they are sent at the end of every
        thermal step and at every rebuild."""
        due = (sim.step_count + 1) % self.interval == 0
        self._contact = None
        if not (due or sampled):
            return None
        n = sim.state.n_owned
        if sampled:
            self.flux_cond[:] = 0.0
        buffers = self._cache.get("contact")
        if buffers is None or buffers[0].shape[0] != n:
            buffers = self._cache["contact"] = (np.zeros(n), np.zeros(n))
        elif self._contact_dirty:
            # the thermal step leaves them zero as it uses them (advance_shells' consume):
            # only a pass that no step used (a sampled step alone, the start's) needs clearing
            for buffer in buffers:
                buffer.fill(0.0)
        self._contact_dirty = True       # until a thermal step consumes them
        if due:                  # a sampled step without a thermal step only wants the flux
            self._contact = buffers
        if "heat_params" not in self._cache:
            self._cache["heat_params"] = np.array([self.lam, self.height, *self.region_bounds()])
        return (self.T_surface, self._cache["heat_params"], *buffers, self.flux_cond)

    # ----- helpers
    def region_b(self, x, n):
        """1 for particles between the held regions (all of them between walls)."""
        if self.walls or not self.th.region:
            return np.ones(n)
        y = np.mod(x[:n, 1], self.height)
        return ((y >= self.th.region) & (y < self.height - self.th.region)).astype(np.float64)

    def uniform(self, state, n):
        """Whether the owned particles are all of one radius and mass (kept per layout): their
        per-particle constants are then those of the first, made once (the powers of every
        radius took a third of a millisecond per layout at 11,000 particles)."""
        if "uniform" not in self._cache:
            radius, mass = state.radius[:n], state.mass[:n]
            self._cache["uniform"] = bool(n) and bool(np.all(radius == radius[0]) and np.all(mass == mass[0]))
        return self._cache["uniform"]

    def _per_particle(self, state, n, of_rows):
        """of_rows(m), a constant of each of the first m owned rows, for all n: computed for
        the first row alone when the particles are uniform."""
        if self.uniform(state, n):
            return np.full(n, of_rows(1)[0])
        return of_rows(n)

    def rho_c(self, state, n):
        if "rho_c" not in self._cache:
            self._cache["rho_c"] = self._per_particle(
                state, n, lambda m: state.mass[:m] / (4.0 / 3.0 * math.pi * state.radius[:m] ** 3) * self.cp)
        return self._cache["rho_c"]

    def surface_capacity(self, state, n):
        if "capacity" not in self._cache:
            surface_cell = 1.0 - ((self.shells - 1) / self.shells) ** 3
            rho_c = self.rho_c(state, n)
            self._cache["capacity"] = self._per_particle(
                state, n, lambda m: rho_c[:m] * 4.0 / 3.0 * math.pi * state.radius[:m] ** 3 * surface_cell)
        return self._cache["capacity"]

    def alpha(self, state, n, volume_fraction_of_bins):
        if self.th.nusselt == "fixed":
            if "alpha" not in self._cache:
                self._cache["alpha"] = np.full(n, self.th.alpha)
            return self._cache["alpha"]
        if self.th.nusselt == "ranz_marshall":       # a single sphere: no dependence on the bed
            if "alpha" not in self._cache:
                nu = nusselt("ranz_marshall", self.th.reynolds, self.th.prandtl, 1.0)
                self._cache["alpha"] = nu * self.th.fluid_conductivity / (2.0 * state.radius[:n])
            return self._cache["alpha"]
        # Gunn: the local volume fraction from y bins
        index = np.clip((np.mod(state.x[:n, 1], self.height) / self.height * self.bins).astype(np.int64), 0, self.bins - 1)
        eps = 1.0 - volume_fraction_of_bins[index]
        nu = np.array([nusselt(self.th.nusselt, self.th.reynolds, self.th.prandtl, e) for e in eps])
        return nu * self.th.fluid_conductivity / (2.0 * state.radius[:n])

    def factors(self, st, n, rho_c, alpha):
        """shell_factors (lumped: lumped_factors) of the current layout (the cache is
        cleared with it), for the thermal step they were made for; made afresh each step
        under Gunn's correlation, whose alpha follows the bed."""
        if self._cache.get("factors_dt") == self.dt:
            return self._cache["factors"]
        # one elimination per class of equal (radius, rho c, alpha): the kernel then reads a
        # small table instead of 400 bytes per particle (a polydisperse bed keeps one each)
        keys = np.stack([st.radius[:n], rho_c[:n], alpha[:n]], axis=1)
        if n and np.all(keys == keys[0]):
            classes, factor_class = keys[:1], np.zeros(n, dtype=np.int32)
        elif not self.may_share:
            classes, factor_class = keys, np.empty(0, dtype=np.int32)
        else:
            classes, factor_class = np.unique(keys, axis=0, return_inverse=True)
            factor_class = factor_class.reshape(-1).astype(np.int32)
            if len(classes) > n // 4:                  # hardly shared: the particles' own rows read best
                classes, factor_class = keys, np.empty(0, dtype=np.int32)
        radius, rho_c_class, alpha_class = (np.ascontiguousarray(classes[:, k]) for k in range(3))
        if self.shells == 1:
            table, surface = _NO_SHELL_TABLE, lumped_factors(len(classes), radius, rho_c_class, alpha_class, self.dt)
        else:
            table, surface = shell_factors(len(classes), self.shells, radius, rho_c_class, self.lam, alpha_class, self.dt)
        factors = (table, surface, factor_class)
        if self.th.nusselt != "gunn":
            self._cache["factors"], self._cache["factors_dt"] = factors, self.dt
        return factors

    def local_volume_fraction(self, st, box, domain):
        """Solid fraction in each y bin (for Gunn's correlation)."""
        n = st.n_owned
        index = np.clip((np.mod(st.x[:n, 1], self.height) / self.height * self.bins).astype(np.int64), 0, self.bins - 1)
        solid = domain.sum(np.bincount(index, weights=4.0 / 3.0 * math.pi * st.radius[:n] ** 3, minlength=self.bins))
        return solid / (box.volume / self.bins)

    # ----- the thermal step
    def step(self, sim):
        st, domain, box = sim.state, sim.domain, sim.box
        n = st.n_owned
        if self.energy0 is None:
            self.energy0 = self.energy(st)
        kept = self._kept_arguments(sim)
        if kept is not None:          # the force pass took the contacts and nothing else adds heat
            transferred, added = self._advance_and_hold(*kept)     # consumes q and the conductances
            self._contact = None
            self._contact_dirty = False
            self._check_coupling(domain)
            self._close_step(sim, n, transferred, 0.0, added)
            return
        if self.radiation is not None:
            with sim.timers.phase("radiation"):
                domain.update_ghosts(st, deep=True)      # the radiation halo moves only now
        b_lo, b_hi = self.region_bounds()
        consumed = self._contact is not None
        if consumed:                          # the force pass of this step took the contacts
            q, conductance = self._contact
            self._contact = None
        else:                                 # a step driven without a force pass
            q, conductance = np.zeros(n), np.zeros(n)
            self.flux_cond[:] = 0.0
            shifts = np.empty((27, 3))
            image_shifts(box.lengths, sim.pair_offset, shifts)
            contact_heat(st.x, st.radius, n, sim.nlist.start, sim.nlist.partners, sim.nlist.images, shifts,
                         self.T_surface, self.lam, q, conductance, self.height, b_lo, b_hi, self.flux_cond)
        from_walls = 0.0
        if self.walls and self.th.top is not None:
            from_walls = wall_heat(st.x, st.radius, n, self.height, self.lam, self.th.bottom, self.th.top,
                                   self.T_surface, q, conductance)
        if self.radiation is not None:
            with sim.timers.phase("radiation"):
                self.radiation.heat(sim, self, self.T_surface, q, b_lo, b_hi)
        rho_c = self.rho_c(st, n)
        alpha = self.alpha(st, n, self.local_volume_fraction(st, box, domain) if self.th.nusselt == "gunn" else None)
        factors = self.factors(st, n, rho_c, alpha)
        # the coupling limits come out of the step's first advance_shells call; a refusal
        # (on every rank alike) ends the run, so a step it stops is never written
        coupling = (conductance, *self.coupling_inverses(st, n, factors), self._limits)
        surface = self.T_surface[:n]                     # the new surface temperatures go straight in
        if self.radiation is not None:
            # radiation is stiff (T^3, Pi2 up to 1e6): a trial step gives the surface
            # temperatures and their response to heat, the exchange is then taken implicitly
            trial, response = np.empty(n), np.empty(n)
            advance_shells(self.T_shells.copy(), n, self.th.fluid, q, *factors, trial, response, *coupling, False)
            self._check_coupling(domain)
            with sim.timers.phase("radiation"):
                q += self.radiation.implicit_heat(sim, self, trial, response, b_lo, b_hi)
            coupling = (conductance, _NONE, _NONE, _NONE)
        # consumes q and the conductances: the force pass's buffers are left zero for the next step
        transferred, added = self._advance_and_hold(n, q, factors, surface, *coupling, self._held_rows(st, rho_c))
        if consumed:
            self._contact_dirty = False
        if self.radiation is None:
            self._check_coupling(domain)
        else:
            from_walls += self.radiation.wall_heat           # radiating walls (explicit + implicit part)
        self._close_step(sim, n, transferred, from_walls, added)

    def _held_rows(self, st, rho_c):
        """The held regions' arguments of the model's kernel (lumped: advance_lumped's,
        else hold_regions' but for the temperatures), or None without held regions."""
        if not self.th.region:
            return None
        if self.shells == 1:
            return (*self.hold, st.x, self.height, self.th.region, self.th.bottom, self.th.top)
        return (self.region_rows, st.x, st.radius, rho_c, self.height, self.th.region, self.th.bottom, self.th.top)

    def _advance_and_hold(self, n, q, factors, surface, conductance, inverse_surface_conductance, inverse_capacity,
                          limits, held):
        """The shells' implicit step (consuming q and the conductances), then the held
        regions (`held`: _held_rows); returns (heat to the fluid [W], energy the held rows
        took [J]). The lumped model holds inside its update (advance_lumped, by the codes of
        hold_codes: as a pass of its own the step took 12 % longer, as indexed rows in its
        blocks a third of it); the shells' update is too large a block for that, so
        hold_regions follows it."""
        if self.shells == 1:
            table, lumped, factor_class = factors
            transferred, raised = advance_lumped(self.T_shells, n, self.th.fluid, q, lumped, factor_class, surface,
                                                 _NONE, conductance, inverse_capacity, limits, True,
                                                 *(held if held is not None else _NO_HELD))
            return transferred, raised * self.dt
        transferred = advance_shells(self.T_shells, n, self.th.fluid, q, *factors, surface, _NONE, conductance,
                                     inverse_surface_conductance, inverse_capacity, limits, True)
        added = hold_regions(self.T_shells, *held, surface) if held is not None else 0.0
        return transferred, added

    def _close_step(self, sim, n, transferred, from_walls, added):
        """The surface temperatures to the ghosts, the budgets, the step count."""
        sim.domain.update_ghost_values(self.T_surface)       # for the next force pass (and radiation)
        self.q_trans_local = transferred                     # heat rate to the fluid [W]
        self.transferred += self.dt * self.q_trans_local
        self.boundary += self.dt * from_walls + added
        self.steps += 1
        # a NaN or inf surface temperature makes its transfer, hence the sum, non-finite
        # (checked here: fastmath kernels may assume finite values)
        if n and not math.isfinite(transferred):
            sim.health.flag_temperature()       # reduced with the next step's check: no extra message

    def _kept_arguments(self, sim):
        """_advance_and_hold's arguments for a thermal step that needs nothing else: the
        force pass took the contacts, no radiation, no heated walls, alpha fixed by the
        layout (not Gunn's). Kept per layout (the cache is cleared with it) and checked
        against the arrays they hold: with coupling_interval = 1 the step's Python
        (attribute lookups, a dozen calls, in a cache the DEM step just evicted) cost
        about as much as its kernels."""
        if (self._contact is None or self.radiation is not None or self.th.nusselt == "gunn"
                or (self.walls and self.th.top is not None)):
            return None
        st = sim.state
        kept = self._cache.get("kept")
        if (kept is None or kept[0] is not self._contact[0] or kept[1] is not st.x or kept[2] is not self.T_shells
                or kept[3] is not self.T_surface or kept[4] != self.dt):
            n = st.n_owned
            q, conductance = self._contact
            rho_c = self.rho_c(st, n)
            factors = self.factors(st, n, rho_c, self.alpha(st, n, None))
            arguments = (n, q, factors, self.T_surface[:n], conductance, *self.coupling_inverses(st, n, factors),
                         self._limits, self._held_rows(st, rho_c))
            kept = self._cache["kept"] = (q, st.x, self.T_shells, self.T_surface, self.dt, arguments)
        return kept[5]

    def coupling_inverses(self, st, n, factors):
        """1 / (A g) of the surface node (empty without shells) and 1 / C of the surface
        shell per particle, kept per layout (the check multiplies, every step); one value
        each when all particles are of one class (`factors` has one row)."""
        if "inverse_capacity" not in self._cache:
            m = 1 if factors[1].shape[0] == 1 else n
            radius = st.radius[:m]
            # the surface node has no capacity: T_s = T_last + Q / (A g), g = 2 lambda n / R; an
            # exchange conductance above A g would make it overshoot whatever the step
            self._cache["inverse_surface_conductance"] = (
                1.0 / (4.0 * math.pi * radius ** 2 * 2.0 * self.lam * self.shells / radius)
                if self.shells > 1 else np.empty(0))
            self._cache["inverse_capacity"] = 1.0 / self.surface_capacity(st, n)[:m]
        return self._cache["inverse_surface_conductance"], self._cache["inverse_capacity"]

    def _check_coupling(self, domain):
        """Explicit contact exchange stays monotone (no overshoot) while
        dt * sum(G) <= heat capacity of the surface shell, and the surface node holds
        while sum(G) <= A g; beyond either, refuse, on every rank alike (the limits the
        shell pass found are reduced, so no rank waits for one that stopped; one rank
        looks at its own, without building the reduction's list)."""
        limits = self._limits
        if domain.size == 1 and limits[0] <= 1.0 and limits[1] * self.dt <= 1.0:
            return
        thin, worst = domain.max([limits[0], limits[1] * self.dt])
        if thin > 1.0:
            raise RunError(f"the surface shell is too thin for the heat exchanged through it ({thin:.2f}x "
                           f"its conductance): lower thermal.shells (now {self.shells}) or use thermal.model = 'lumped'",
                           collective=True)
        if worst > 1.0:
            if self.interval > 1:
                fix = f"lower thermal.coupling_interval (now {self.interval})"
            else:     # one DEM step already: only a shorter DEM step or a thicker surface shell helps
                # checked every thermal step, this is the first excursion: deeper overlaps may follow
                fix = (f"the thermal step is one DEM step already: raise integration.steps_per_contact (now "
                       f"{self.steps_per_contact:g}; try {2 * self.steps_per_contact:g})"
                       + (f", or use fewer thermal.shells (now {self.shells})" if self.shells > 1 else ""))
            raise RunError(f"the thermal step {self.dt:.3g} s is above the contact coupling limit "
                           f"({worst:.2f}x); {fix}", collective=True)

    # ----- diagnostics
    def energy(self, st):
        n = st.n_owned
        return shell_energy(self.T_shells, n, st.radius, self.rho_c(st, n))

    def sample(self, sim):
        """The thermal series (5.43-5.47); radiation adds its own columns."""
        st, domain, box = sim.state, sim.domain, sim.box
        n = st.n_owned
        rho_c = self.rho_c(st, n)
        t_vol = volume_mean(self.T_shells, n)
        in_b = self.region_b(st.x, n)
        heat = st.mass[:n] * self.cp * t_vol                          # m c_p T_vol per particle
        n_b = domain.sum(float(np.sum(in_b)))
        local = np.zeros(8)
        local[0:3] = (in_b * heat) @ st.v[:n]          # sum m c_p T v over region B
        local[3:6] = (in_b * st.mass[:n]) @ st.v[:n]   # sum m v
        local[6] = float(np.sum(in_b * heat))
        local[7] = float(np.sum(in_b * st.mass[:n]))
        sums = domain.sum(local)
        mcTv, mv, mcT, m_b = sums[0:3], sums[3:6], sums[6], sums[7]
        v_drift = mv / m_b if m_b > 0 else np.zeros(3)
        height_b = self.height - 2 * self.th.region
        volume_b = box.lengths[0] * box.lengths[2] * height_b
        q_conv = (mcTv - v_drift * mcT) / volume_b
        q_cond = domain.sum(self.flux_cond) / volume_b
        energy = domain.sum(shell_energy(self.T_shells, n, st.radius, rho_c))
        initial = domain.sum(self.energy0 if self.energy0 is not None else shell_energy(self.T_shells, n, st.radius, rho_c))
        transferred, boundary = domain.sum(self.transferred), domain.sum(self.boundary)
        row = {
            "q_conv": q_conv,
            "q_cond": q_cond,
            "q_trans": domain.sum(self.q_trans_local),
            "q_ref": (-self.lam * (self.th.top - self.th.bottom) / height_b) if self.th.top is not None else 0.0,
            "n_region_b": n_b,
            "thermal_energy": energy,
            "thermal_energy_transferred": transferred,
            "thermal_energy_boundary": boundary,
            # stored - initial - (boundary - transferred): zero to round-off
            "thermal_energy_residual": energy - initial - (boundary - transferred),
            "mean_temperature": domain.sum(float(np.sum(t_vol))) / max(domain.sum(float(n)), 1.0),
        }
        if self.radiation is not None:
            flux = self.radiation.explicit_flux.value + self.radiation.implicit_flux.value
            row["q_rad"] = domain.sum(flux) / volume_b     # (5.47)
            row["q_tot"] = row["q_conv"] + row["q_cond"] + row["q_rad"]      # (5.49)
            # share of the emission no neighbour within the cutoff receives (widen the cutoff if large)
            row["radiation_escaping"] = self.radiation.escaping
        return row

    def snapshot_fields(self, sim):
        n = sim.state.n_owned
        return {"T": np.ascontiguousarray(self.T[:n]), "T_surface": self.T_surface[:n],
                "T_vol": volume_mean(self.T_shells, n)}

    def shell_radii(self):
        """Node radii relative to the particle radius (the centre for the lumped model)."""
        if self.shells == 1:
            return np.array([0.0])
        return (np.arange(self.shells) + 0.5) / self.shells


def count_weighted_mean(values, counts):
    """Time average of a flux series weighted by the particle count of region B at
    each sample (5.46): sum_t n_B(t) q(t) / sum_t n_B(t). values: (k, ...) array."""
    values, counts = np.asarray(values, dtype=np.float64), np.asarray(counts, dtype=np.float64)
    weights = counts.reshape((-1,) + (1,) * (values.ndim - 1))
    return np.sum(weights * values, axis=0) / np.sum(counts)
