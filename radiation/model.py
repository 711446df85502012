"""Radiative exchange between particles within a cutoff (dissertation 5.27), grey
diffuse surfaces, with reflection.

Each unordered pair carries one symmetric pair factor AF = (A_i F_ij + A_j F_ji)/2
and exchanges Q = AF (J_j - J_i) into i: what i gains j loses, bitwise alike on
both ranks of a pair split by a slab face, so the total radiative heat rate is
zero to round-off. Black surfaces: J = sigma T^4. Grey: J = eps sigma T^4 +
(1 - eps) G with the irradiation G_i = (sum_j AF_ij J_j + (A_i - sum_j AF_ij) J_i)/A_i
(what the cutoff does not reach returns to i), either solved exactly (conjugate
gradients over the pair network) or by the dissertation's successive reflections
(5.28-5.32). The rates are then taken implicitly in the surface temperatures
(`implicit_heat`), which keeps hot scenes bounded at any step. Arrays only; ranks
only through `domain`.
"""
import math

import numpy as np

from pdem.box import image_shifts, minimum_image
from pdem.jit import as_index, kernel
from pdem.neighbours import NeighbourList
from pdem.errors import RunError
from pdem.ids import id_buckets, id_range, split_pair_key, unordered_pair_keys_of
from pdem.models import Declared, Model
from thermal.kernels import region_weight

from .exact import table as exact_table

from .beams import beam_pattern, beam_view_factors
from .pair_system import gather_pairs, pair_weight_sums, solve_pair_system
from .view_factors import equal_area_points, half_pair_rows, point_layout, row_view_factors, transpose_pairs

SIGMA = 5.670374419e-8
MAX_BOUNCES = 10000      # successive reflections before the iteration gives up
# The implicit step's solve, to this residual. Not a knob: its bound on the temperatures
# holds only for a converged solve. With Pi2 = 1e6 and steps 1,000x the explicit limit,
# 1e-6 stayed within the range, and 1e-5 or looser left it by orders of magnitude within
# five steps. In an ordinary bed, from its warm start, it takes 4-5 iterations at 1e-12
# and 2 at 1e-6 (twenty-second session).
IMPLICIT_TOLERANCE = 1e-12


@kernel
def _remap_pairs(lo, hi, af, sorted_ids, order, n_owned, x, radius, skin, box, periodic, offset):
    """The stored pairs (id lo, id hi, AF) in the current layout: a row for every pair
    with an owned end (that end first) and its partner, owned or the ghost copy within
    reach (r_i + r_j + skin, as the list would have found it), with its image code."""
    count = lo.shape[0]
    lowest, shift, starts = id_buckets(sorted_ids)
    rows = np.empty(count, dtype=np.int32)       # int32 as the half list's (kept_by_row makes them starts)
    cols = np.empty(count, dtype=np.int32)
    codes = np.empty(count, dtype=np.int8)
    values = np.empty(count)
    m = 0
    for k in range(count):
        a0, a1 = id_range(lo[k], sorted_ids, lowest, shift, starts)
        b0, b1 = id_range(hi[k], sorted_ids, lowest, shift, starts)
        row = -1
        for c in range(a0, a1):
            if order[c] < n_owned:
                row, first, last = order[c], b0, b1
        if row < 0 or (b0 < b1 and order[b0] < n_owned and order[b0] < row):
            for c in range(b0, b1):
                if order[c] < n_owned:
                    row, first, last = order[c], a0, a1
        if row < 0:
            continue                       # no end of it lives here now
        for c in range(first, last):
            j = order[c]
            if j == row or (j < n_owned and j < row):
                continue
            dx, dy, dz, kx, ky, kz = minimum_image(x[row, 0] - x[j, 0], x[row, 1] - x[j, 1], x[row, 2] - x[j, 2],
                                                   box, periodic, offset)
            reach = radius[row] + radius[j] + skin
            if dx * dx + dy * dy + dz * dz < reach * reach:
                rows[m], cols[m], values[m] = row, j, af[k]
                codes[m] = int(kx + 1.0) + 3 * int(ky + 1.0) + 9 * int(kz + 1.0)
                m += 1
                break
    return rows[:m], cols[:m], codes[:m], values[:m]


@kernel
def kept_by_row(rows, cols, values, codes, keep, n_rows):
    """The pairs with keep set, by row (rows in [0, n_rows)) and in their order within a
    row (a counting sort: the pairs carried over a rebuild come in id-pair order), as
    the rows' starts (row i's pairs in start[i]:start[i+1]), int32 partners, values and
    int8 image codes: what a pair costs while it is kept. One pass, where numpy's
    boolean and fancy indexing took ~0.7 s on 13 million pairs. Pairs that already come
    by row (a fresh update's half list) are copied without a branch, every one written
    and the slot advanced by keep: whether a pair is kept is a coin toss (the hidden
    ones are not), and the branch took 0.16 s of a 2.2 s update at 200,000 particles."""
    start = np.zeros(n_rows + 1, dtype=np.int64)
    by_row = True
    for k in range(rows.shape[0]):
        start[rows[k] + 1] += keep[k]
        by_row &= k == 0 or rows[k] >= rows[k - 1]
    for i in range(n_rows):
        start[i + 1] += start[i]
    count = start[n_rows]
    out_cols = np.empty(count + 1, dtype=np.int32)       # + 1: the branch-free copy writes past the last kept
    out_values = np.empty(count + 1)
    out_codes = np.empty(count + 1, dtype=np.int8)
    if by_row:
        slot = as_index(0)
        for k in range(rows.shape[0]):
            out_cols[slot], out_values[slot], out_codes[slot] = cols[k], values[k], codes[k]
            slot += as_index(keep[k])
    else:
        fill = start[:-1].copy()
        for k in range(rows.shape[0]):
            if keep[k]:
                slot = fill[rows[k]]
                fill[rows[k]] += 1
                out_cols[slot], out_values[slot], out_codes[slot] = cols[k], values[k], codes[k]
    return start, out_cols[:count], out_values[:count], out_codes[:count]


@kernel
def taken_in_order(keys, values, order):
    """(keys[order], values[order]) in one pass."""
    out_keys = np.empty(order.shape[0], dtype=np.int64)
    out_values = np.empty(order.shape[0])
    for k in range(order.shape[0]):
        out_keys[k], out_values[k] = keys[order[k]], values[order[k]]
    return out_keys, out_values


@kernel
def chord_conductances(start, pair_j, AF, theta, out, sums):
    """s_ij = sigma AF (Theta_i + Theta_j)(Theta_i^2 + Theta_j^2) per pair (by row, as
    gather_pairs takes them) into out, in one pass (the numpy expression held six
    pair-sized temporaries at the run's memory peak), and in the same pass sums_i =
    sum_j s_ij over both ends of every pair (the ghosts' rows hold what nothing reads):
    what pair_weight_sums would give, to the bit (the same additions in the same order),
    for the implicit step's diagonal, without a product of its own every thermal step."""
    sums[:] = 0.0
    for i in range(start.shape[0] - 1):
        ti = theta[i]
        own = 0.0
        for k in range(as_index(start[i]), as_index(start[i + 1])):
            j = as_index(pair_j[k])
            tj = theta[j]
            s = SIGMA * AF[k] * (ti + tj) * (ti * ti + tj * tj)
            out[k] = s
            own += s
            sums[j] += s
        sums[i] += own


@kernel
def _exchange(start, pair_j, AF, J, n_owned, q):
    """Q = AF (J_j - J_i) into i for every pair (by row, as gather_pairs takes them),
    owned ends updated. As in gather_pairs, a row's own heat is summed in a register
    (through memory, each pair waited for the last one's store)."""
    owned_rows = as_index(n_owned)
    for i in range(n_owned):
        begin, end = as_index(start[i]), as_index(start[i + 1])
        if end == begin:
            continue
        own = 0.0
        J_i = J[i]
        for k in range(begin, end):
            j = as_index(pair_j[k])
            heat = AF[k] * (J[j] - J_i)
            own += heat
            if j < owned_rows:
                q[j] -= heat
        q[i] += own


@kernel
def _exchange_flux(start, pair_j, AF, J, n_owned, x, shift, pair_code, height, b_lo, b_hi, flux):
    """The flux sum of (5.47) over region B of _exchange's heat, w Q_ij r_ij with w the
    branch's share inside B, halved for a ghost partner. Summed in registers, and what
    depends on i alone taken once per row. It reads every partner's position and weighs
    every branch: 3.7x the time of the heat alone (28.8 against 7.7 ms on 2.6 million
    pairs), so it runs only when something reads it (DeferredFlux)."""
    fx, fy, fz = 0.0, 0.0, 0.0
    owned_rows = as_index(n_owned)
    for i in range(n_owned):
        x_i, y_i, z_i, J_i = x[i, 0], x[i, 1], x[i, 2], J[i]
        for k in range(as_index(start[i]), as_index(start[i + 1])):
            j = as_index(pair_j[k])
            heat = AF[k] * (J[j] - J_i)
            c = as_index(pair_code[k])
            dx = x_i - x[j, 0] - shift[c, 0]
            dy = y_i - x[j, 1] - shift[c, 1]
            dz = z_i - x[j, 2] - shift[c, 2]
            w = region_weight(y_i, dy, height, b_lo, b_hi) * (1.0 if j < owned_rows else 0.5)
            fx += w * heat * dx
            fy += w * heat * dy
            fz += w * heat * dz
    flux[0] += fx
    flux[1] += fy
    flux[2] += fz


class DeferredFlux:
    """A flux sum (5.47) of a pairwise exchange, made from what its step left
    (_exchange_flux's arguments, the positions copied) when it is first read: only the
    samples and the checkpoints read it, and it was three quarters of the exchange's
    time. The same value, to the bit, whenever it is read."""

    def __init__(self):
        self._value = np.zeros(3)
        self._inputs = None

    def defer(self, *inputs):
        self._inputs = inputs

    def drop(self):
        """Forget the inputs (their step is being replaced): what they hold is freed."""
        self._inputs = None

    @property
    def value(self):
        if self._inputs is not None:
            self._value = np.zeros(3)
            _exchange_flux(*self._inputs, self._value)
            self._inputs = None
        return self._value

    @value.setter
    def value(self, flux):
        self._value, self._inputs = np.array(flux, dtype=np.float64), None


class RadiationModel(Model):
    """A heat source of the thermal model (which it requires and attaches to), with its
    own declared state: pair factors by id pair, the wall factors per particle, and
    the counters that set when factors and rates are due."""
    name = phase = "radiation"

    def __init__(self, scene, thermal):
        thermal.attach(self)
        r, d = scene.radiation, scene.derived
        self.eps = r.emissivity
        self.shadowing, self.beam_rays = r.shadowing, r.beam_rays
        if self.shadowing == "beams":
            self.beam_lines = beam_pattern(self.beam_rays)
        else:
            points = equal_area_points(r.surface_points)
            self.points = (points, *point_layout(points))
        self.cutoff = r.cutoff * d.max_diameter
        # the half list reaches r_i + r_j + skin: that is the cutoff for the smallest pair
        self.list_args = (d.max_diameter, self.cutoff - d.min_diameter)
        self.periodic = r.periodic_exchange
        self.update_interval, self.view_factor_interval = r.update_interval, r.view_factor_interval
        self.reflection = r.reflection
        self.tolerance = r.radiosity_tolerance
        self.exact = r.solid_angle == "exact"
        self.table = exact_table() if self.exact else np.ones((4, 4))     # the fit needs none
        self.i_break = r.reflection_tolerance
        th = d.thermal
        # black walls at the wall temperatures take part like neighbours (F = 1/2 unshadowed)
        self.walls = (scene.box.boundary == "walls" and r.wall_exchange and th is not None and th.top is not None)
        self.wall_flags = np.array([1, 1] if self.walls else [0, 0], dtype=np.int64)
        self.wall_J = SIGMA * np.array([th.bottom, th.top]) ** 4 if self.walls else np.zeros(2)
        self.wall_T = np.array([th.bottom, th.top]) if self.walls else np.zeros(2)
        self.height = d.box[1]
        self.wall_af = None              # A_i F_i,wall (owned, 2): per particle, migrates with it
        self.radiosity = None            # the last exact radiosity (owned): the next solve starts from it
        self.wall_heat = 0.0             # radiative heat from the walls in the last thermal step [W], owned
        self.wall_heat_explicit = 0.0
        self.nlist = None
        self.builds_seen = -1
        self.updates = 0
        self.q_rad = np.zeros(0)         # explicit rates at the last update [W], owned
        self.explicit_flux = DeferredFlux()     # of the explicit rates at the last update
        self.implicit_flux = DeferredFlux()     # of the implicit increments of the last thermal step
        self._positions = None                  # the copy of x this thermal step's deferred fluxes read
        self.escaping = math.nan         # area-weighted share of emission no neighbour within the cutoff receives
        self.pairs = None
        self.stored = None               # the last pair factors by id pair
        self.iterations = 0              # of the last reflection solve
        self.linearised = None           # pairs, chord conductances s_ij and k_i, surface temperatures of the update,
                                         # the walls' chords, the pairs' chords summed per particle
        self.iterations_implicit = 0     # CG iterations of the last implicit step

    def _pair_list(self, sim):
        """The radiation pairs of the current layout from a fresh half list: start (CSR
        over the owned rows), partners (owned or ghost, int32) and image codes (int8);
        the list's own arrays are freed (rebuilt at the next update)."""
        st, box, domain = sim.state, sim.box, sim.domain
        n = st.n_owned
        if self.nlist is None:
            self.nlist = NeighbourList(domain.frame, *self.list_args, index_type=np.int32)
        self.nlist.set_frame(domain.frame)
        # the images are those of the main list's reference (positions are wrapped only
        # at rebuilds: searched wrapped, unwrapped=True), so the exchange can displace
        # them with sim.pair_offset
        self.nlist.build(st.x, st.radius, n, box.lengths, sim.pair_offset, unwrapped=True)
        n_pairs = int(self.nlist.start[n])
        start = self.nlist.start.copy()
        cols, codes = self.nlist.partners[:n_pairs], self.nlist.images[:n_pairs]   # views: no copies
        self.nlist.drop_pairs()
        return start, cols, codes

    def _pair_factors(self, sim):
        """Fresh view factors: AF = (A_i F_ij + A_j F_ji)/2 for every pair, each half
        added by the row that computes it straight into the pair (the update's peak
        memory is the pair arrays: the half list, its transpose and one value each)."""
        st, box, domain = sim.state, sim.box, sim.domain
        n = st.n_owned
        self.pairs = self.stored = self.linearised = None   # replaced below: not held beside the new ones
        start, cols, codes = self._pair_list(sim)
        rows = half_pair_rows(start)
        bstart, transposed = transpose_pairs(n, start, rows, cols, codes)
        shift = np.empty((27, 3))
        image_shifts(box.lengths, sim.pair_offset, shift)
        area = 4.0 * math.pi * st.radius ** 2
        af = np.zeros(len(cols))
        pairs = (n, start, rows, cols, codes, bstart, transposed, 0.5 * area, af.reshape(-1, 1), shift)
        if self.shadowing == "beams":
            F_wall = beam_view_factors(st.x, st.radius, st.ids, *pairs, self.beam_lines, self.beam_rays, self.cutoff, self.wall_flags,
                                       self.height, self.exact, self.table)
        else:
            F_wall = row_view_factors(st.x, st.radius, *pairs, *self.points, self.cutoff, self.wall_flags, self.height, self.exact,
                                      self.table)
        del bstart, transposed, pairs         # the transpose is freed here, before the pairs are kept
        self.wall_af = area[:n, None] * F_wall
        ghost = np.nonzero(cols >= n)[0]
        if len(ghost):       # the ghost's half, A_j F_ji / 2, was computed on j's own rank
            af[ghost] += domain.exchange_pair_values(rows[ghost], cols[ghost], af[ghost], st.ids)
        self._keep_pairs(sim, rows, cols, af, codes)
        del rows, cols, codes, af
        keys = self._keys(st.ids, self.pairs[0], self.pairs[1])
        order = np.argsort(keys)
        self.stored = taken_in_order(keys, self.pairs[2], order)   # by id pair, to outlive rebuilds
        # a box under two cutoffs (one id pair, several images): recompute at every rebuild
        # instead; decided alike on every rank, since a fresh computation exchanges values
        unusable = bool(np.any(np.diff(self.stored[0]) == 0))
        if domain.max(float(unusable)) > 0.0:
            self.stored = None

    def _carried_pair_factors(self, sim):
        """After a neighbour rebuild (new layout) between view-factor updates: the pair
        factors last computed, remapped by id pair to the new indices and images
        (pairs that came within the cutoff since have none until the next update).
        A pair split by a slab face is stored on both ranks (its particles carry their
        pairs when they migrate), so both sides keep it alike."""
        st, box = sim.state, sim.box
        self.pairs = self.linearised = None   # of the old layout, replaced below: not held beside the new ones
        stored_keys, stored_af = self.stored
        order = np.argsort(st.ids, kind="stable")
        rows, cols, codes, af = _remap_pairs(*split_pair_key(stored_keys), stored_af,
                                             st.ids[order], order, st.n_owned, st.x, st.radius,
                                             self.list_args[1], box.lengths,
                                             sim.domain.frame.periodic, sim.pair_offset)
        self._keep_pairs(sim, rows, cols, af, codes)

    @staticmethod
    def _keys(ids, start, cols):
        """The id-pair keys of pairs by row (kept_by_row's starts and partners)."""
        return unordered_pair_keys_of(ids, half_pair_rows(start), cols)

    def _keep_pairs(self, sim, rows, cols, af, codes):
        st, box, domain = sim.state, sim.box, sim.domain
        n = st.n_owned
        keep = af > 0.0
        if not self.periodic:        # no exchange across the box faces (5.5): images and shifted ghosts out
            keep &= (codes == 13) & np.all((st.x[cols] >= 0) & (st.x[cols] < box.lengths), axis=1)
        # by row: the pair sums keep a row's own sum in a register
        self.pairs = kept_by_row(rows, cols, af, codes, keep, n)
        del keep
        seen = np.empty(n)
        pair_weight_sums(self.pairs[0], self.pairs[1], self.pairs[2], n, seen)
        if self.walls:
            seen += self.wall_af.sum(axis=1)
        self.seen = seen                                       # sum_j AF_ij (walls too) of the owned particles
        area = 4.0 * math.pi * st.radius[:n] ** 2
        total_area = domain.sum(float(np.sum(area)))
        self.escaping = 1.0 - domain.sum(float(np.sum(seen))) / total_area if total_area > 0 else 0.0

    def _radiosity(self, domain, emission, area, n):
        """J of every particle (owned and ghosts): black, the exact grey-diffuse
        solution, or the dissertation's successive reflections (5.28-5.32)."""
        J = emission.copy()
        if self.eps == 1.0:
            return J
        row_start, pj, af, _ = self.pairs
        eps = self.eps
        if self.reflection == "exact":
            # (A eps/(1-eps) + sum AF) J_i - sum_j AF_ij J_j = A eps E_b/(1-eps)
            diag = area[:n] * eps / (1.0 - eps) + self.seen
            rhs = area[:n] * eps / (1.0 - eps) * emission[:n] + self._from_walls(n)
            # from the last update's radiosity, which the temperatures have moved little since
            # (a phi 0.58 bed: 5-6 iterations against 7 from the emission), else the emission
            start = self.radiosity if self.radiosity is not None and len(self.radiosity) == n else emission[:n]
            J, self.iterations = solve_pair_system(domain, (row_start, pj, af), diag, rhs,
                                                   len(J), start, self.tolerance, "the grey radiosity",
                                                   "raise radiation.radiosity_tolerance")
            self.radiosity = J[:n].copy()
            return J
        # successive reflections from J = eps E_b: each bounce reflects (1 - eps) of what
        # arrives; stop once a bounce changes no heat rate by i_break of the first ones (5.32)
        J = eps * emission
        gathered = np.empty(len(J))
        domain.update_ghost_values(J)
        gather_pairs(row_start, pj, af, J, n, gathered)
        gathered[:n] += self._from_walls(n)
        first = domain.max(float(np.max(np.abs(gathered[:n] - self.seen * J[:n]))) if n else 0.0)
        # a bed at one temperature exchanges nothing: judge bounces against round-off then
        floor = 1e-12 * domain.max(float(np.max(self.seen * emission[:n])) if n else 0.0)
        moved = np.empty(len(J))
        for bounce in range(1, MAX_BOUNCES + 1):
            G = (gathered[:n] + (area[:n] - self.seen) * J[:n]) / area[:n]
            before = J.copy()
            J[:n] = eps * emission[:n] + (1.0 - eps) * G
            domain.update_ghost_values(J)
            change = J - before
            gather_pairs(row_start, pj, af, J, n, gathered)
            gathered[:n] += self._from_walls(n)
            gather_pairs(row_start, pj, af, change, n, moved)          # the walls' radiosity does not change
            largest = domain.max(float(np.max(np.abs(moved[:n] - self.seen * change[:n]))) if n else 0.0)
            if largest <= max(self.i_break * first, floor):
                self.iterations = bounce
                return J
        raise RunError(f"the reflection iteration did not fall below radiation.reflection_tolerance = {self.i_break:g} "
                       f"in {MAX_BOUNCES} bounces; raise it or set radiation.reflection = 'exact'", collective=True)

    def _positions_now(self, sim):
        """A copy of the positions (owned and ghosts) for the deferred fluxes: the update and
        the implicit step of a thermal step share it (heat() forgets it as the step begins)."""
        if self._positions is None:
            self._positions = sim.state.x.copy()
        return self._positions

    def _from_walls(self, n):
        """sum over the walls of A_i F_i,wall J_wall (zero without radiating walls)."""
        return self.wall_af @ self.wall_J if self.walls else np.zeros(n)

    def heat(self, sim, thermal, T_surface, q, b_lo, b_hi):
        """Add the radiative heat rates of the owned particles, as they are at the last
        update, to q (updating them every `update_interval` thermal steps and after
        every neighbour rebuild, the view factors every `view_factor_interval` updates)."""
        st, box, domain = sim.state, sim.box, sim.domain
        n = st.n_owned
        rebuilt = sim.nlist.builds != self.builds_seen
        due = self.updates % self.update_interval == 0
        self.implicit_flux.drop()          # this thermal step makes its own,
        self._positions = None             # from its own positions
        if due or rebuilt:
            self.explicit_flux.drop()      # before the new pairs exist beside what it holds
            fresh = due and (self.updates // self.update_interval) % self.view_factor_interval == 0
            if fresh or self.stored is None:
                self._pair_factors(sim)
            elif rebuilt:
                self._carried_pair_factors(sim)
            self.builds_seen = sim.nlist.builds
            row_start, pj, af, codes = self.pairs
            area = 4.0 * math.pi * st.radius ** 2
            J = self._radiosity(domain, SIGMA * T_surface ** 4, area, n)
            shift = np.empty((27, 3))
            image_shifts(box.lengths, sim.pair_offset, shift)
            self.q_rad = np.zeros(n)
            _exchange(row_start, pj, af, J, n, self.q_rad)
            self.explicit_flux.defer(row_start, pj, af, J, n, self._positions_now(sim), shift, codes, thermal.height,
                                     b_lo, b_hi)
            if self.walls:             # not in the flux of 5.47, which is between particles
                from_walls = self._from_walls(n) - self.wall_af.sum(axis=1) * J[:n]
                self.q_rad += from_walls
                self.wall_heat_explicit = float(np.sum(from_walls))
            # the radiosity network in radiosity temperatures Theta = (J/sigma)^(1/4) is linear
            # with chord conductances: AF (J_i - J_j) = s_ij (Theta_i - Theta_j) between surfaces,
            # eps A/(1-eps) (E_b - J) = k_i (T_i - Theta_i) through each grey surface
            theta = np.sqrt(np.sqrt(np.maximum(J, 0.0) / SIGMA))
            # into the last update's array while the pairs are the same: a fresh one of
            # this size is mapped anew by the allocator, and its first touch (page faults)
            # took 4x the pass (27 of 34 ms on 5.2 million pairs)
            chords = self.linearised[2] if self.linearised is not None else None
            self.linearised = None             # the last update's: not held beside the new ones
            if chords is None or len(chords) != len(pj):
                chords = np.empty(len(pj))
            chord_sums = np.empty(len(theta))
            chord_conductances(row_start, pj, af, theta, chords, chord_sums)
            if self.eps < 1.0:
                t, th = T_surface[:n], theta[:n]
                surface = self.eps * area[:n] / (1.0 - self.eps) * SIGMA * (t + th) * (t * t + th * th)
            else:
                surface = np.full(n, np.inf)
            walls = np.zeros((n, 2))
            if self.walls:
                th, tw = theta[:n, None], self.wall_T[None, :]
                walls = SIGMA * self.wall_af * (th + tw) * (th * th + tw * tw)
            self.linearised = (row_start, pj, chords, surface, T_surface.copy(), walls, chord_sums[:n])
        self.updates += 1
        q += self.q_rad

    def implicit_heat(self, sim, thermal, trial_surface, response, b_lo, b_hi):
        """Heat rates [W] to add to the explicit ones so that the exchange is taken at
        the new temperatures: backward Euler on the radiosity network with the chord
        conductances of the last update frozen. Unknowns theta = Theta_new - Theta_ref,
        one per particle; each particle's shells answer a surface heat Q with
        T_s = trial + response Q (the shell step is linear), in series with its surface
        conductance k: kappa = 1/(response + 1/k), and
            (kappa_i + sum_j s_ij) theta_i - sum_j s_ij theta_j = kappa_i (trial_i - T_ref,i),
        then Q_i += sum_j s_ij (theta_j - theta_i): pairwise, so conservative whatever
        the solver leaves. With the exact radiosity the rates are then a linear M-matrix
        network at the new time, so no step, however long, takes a temperature outside
        the range of the old ones."""
        row_start, pj, s, k, T_ref, s_wall, chord_sums = self.linearised
        domain = sim.domain
        n = len(trial_surface)
        sums = chord_sums + s_wall.sum(axis=1)          # the walls: nodes of fixed temperature
        kappa = 1.0 / (response + 1.0 / k)
        theta, self.iterations_implicit = solve_pair_system(
            domain, (row_start, pj, s), kappa + sums, kappa * (trial_surface - T_ref[:n]), len(T_ref),
            trial_surface - T_ref[:n], IMPLICIT_TOLERANCE, "the implicit radiative step",
            "lower thermal.coupling_interval (shorter thermal steps condition it better)")
        # the increments pairwise, their flux (5.47) too when read: the series report the heat moved
        increment = np.zeros(n)
        shift = np.empty((27, 3))
        image_shifts(sim.box.lengths, sim.pair_offset, shift)
        _exchange(row_start, pj, s, theta, n, increment)
        self.implicit_flux.defer(row_start, pj, s, theta, n, self._positions_now(sim), shift, self.pairs[3], thermal.height,
                                 b_lo, b_hi)
        self.wall_heat = 0.0
        if self.walls:
            from_walls = -s_wall.sum(axis=1) * theta[:n]
            increment += from_walls
            self.wall_heat = self.wall_heat_explicit + float(np.sum(from_walls))
        return increment

    # ----- declared state
    def declare(self, sim):
        fields = {}
        if self.walls and self.wall_af is not None:
            fields["wall_af"] = self.wall_af[:sim.state.n_owned]
        if self.radiosity is not None:
            fields["radiosity"] = self.radiosity[:sim.state.n_owned]
        pairs = {"pair_factors": self.stored} if self.stored is not None else {}
        return Declared(fields=fields, pairs=pairs,
                        scalars={"updates": self.updates, "builds_seen": self.builds_seen, "escaping": self.escaping},
                        accumulators={"flux": self.explicit_flux.value, "flux_implicit": self.implicit_flux.value,
                                      "wall_heat": self.wall_heat, "wall_heat_explicit": self.wall_heat_explicit})

    def restore(self, scalars, accumulators):
        self.updates, self.builds_seen = int(scalars["updates"]), int(scalars["builds_seen"])
        self.escaping = float(scalars["escaping"])
        a = accumulators
        self.explicit_flux.value, self.implicit_flux.value = a["flux"], a["flux_implicit"]
        self.wall_heat, self.wall_heat_explicit = float(a["wall_heat"]), float(a["wall_heat_explicit"])

    def adopt(self, sim, fields, pairs):
        if "wall_af" in fields:
            self.wall_af = fields["wall_af"]
        # the solve's start: a checkpoint without it (an older one) starts from the emission
        self.radiosity = fields.get("radiosity")
        if "pair_factors" in pairs:
            keys, af = pairs["pair_factors"]
            keys, first = np.unique(keys, return_index=True)      # a pair a rank got twice
            self.stored = (keys, af[first])
