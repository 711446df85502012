"""Radiative exchange between particles within a cutoff (dissertation 5.27), grey
diffuse surfaces, with reflection through the exact radiosity of the pair network.

Each unordered pair carries one symmetric pair factor AF = (A_i F_ij + A_j F_ji)/2
and exchanges Q = AF (J_j - J_i) into i: what i gains j loses, bitwise alike on
both ranks of a pair split by a slab face, so the total radiative heat rate is
zero to round-off. Black surfaces: J = sigma T^4. Grey: J = eps sigma T^4 +
(1 - eps) G with the irradiation G_i = (sum_j AF_ij J_j + (A_i - sum_j AF_ij) J_i)/A_i
(what the cutoff does not reach returns to i), solved by Jacobi iteration with the
ghosts' radiosities refreshed each sweep. Arrays only; ranks only through `domain`.
"""
import math

import numpy as np

from pdem.box import image_shifts
from pdem.jit import kernel
from pdem.neighbours import NeighbourList
from thermal.kernels import add_pair_heat, branch_share_in_region

from .view_factors import cap_fraction, equal_area_points, visible_share

SIGMA = 5.670374419e-8


@kernel
def _full_adjacency(n_owned, start, partners, images):
    """Both directions of every pair of a half list, as CSR over the owned rows."""
    count = np.zeros(n_owned + 1, dtype=np.int64)
    for i in range(n_owned):
        for k in range(start[i], start[i + 1]):
            count[i + 1] += 1
            j = partners[k]
            if j < n_owned:
                count[j + 1] += 1
    for i in range(n_owned):
        count[i + 1] += count[i]
    fill = count[:-1].copy()
    other = np.empty(count[n_owned], dtype=np.int64)
    code = np.empty(count[n_owned], dtype=np.int64)
    forward = np.empty(start[n_owned], dtype=np.int64)    # entry of (i -> j) per half-list pair
    backward = np.full(start[n_owned], -1, dtype=np.int64)  # entry of (j -> i), -1 for a ghost j
    for i in range(n_owned):
        for k in range(start[i], start[i + 1]):
            j = partners[k]
            other[fill[i]] = j
            code[fill[i]] = images[k]
            forward[k] = fill[i]
            fill[i] += 1
            if j < n_owned:
                other[fill[j]] = i
                code[fill[j]] = 26 - images[k]     # the opposite image
                backward[k] = fill[j]
                fill[j] += 1
    return count, other, code, forward, backward


@kernel
def _row_view_factors(x, radius, n_owned, row_start, other, code, shift, points, cutoff):
    """F for every adjacency entry (i -> j): nearest surface first, the cap fraction of
    the corrected solid angle scaled by the share of its points no nearer one took."""
    F = np.zeros(other.shape[0])
    taken = np.zeros(points.shape[0], dtype=np.bool_)
    for i in range(n_owned):
        a, b = row_start[i], row_start[i + 1]
        if a == b:
            continue
        gaps = np.empty(b - a)
        for e in range(a, b):
            j = other[e]
            dx = x[j, 0] + shift[code[e], 0] - x[i, 0]
            dy = x[j, 1] + shift[code[e], 1] - x[i, 1]
            dz = x[j, 2] + shift[code[e], 2] - x[i, 2]
            gaps[e - a] = math.sqrt(dx * dx + dy * dy + dz * dz) - radius[i] - radius[j]
        taken[:] = False
        for o in np.argsort(gaps):
            e = a + o
            j = other[e]
            dx = x[j, 0] + shift[code[e], 0] - x[i, 0]
            dy = x[j, 1] + shift[code[e], 1] - x[i, 1]
            dz = x[j, 2] + shift[code[e], 2] - x[i, 2]
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dist > cutoff or dist == 0.0:
                continue
            f, cos_star = cap_fraction(dist, radius[i], radius[j])
            F[e] = f * visible_share(points, taken, dx / dist, dy / dist, dz / dist, cos_star)
    return F


@kernel
def _exchange(pair_i, pair_j, AF, J, n_owned, x, shift, pair_code, height, b_lo, b_hi, q, conductance,
              T_surface, flux):
    """Q = AF (J_j - J_i) into i for every pair; owned ends updated; the radiative
    conductance 4 sigma T^3 AF feeds the thermal coupling check."""
    total = 0.0
    for k in range(pair_i.shape[0]):
        i, j = pair_i[k], pair_j[k]
        heat = AF[k] * (J[j] - J[i])
        t = max(T_surface[i], T_surface[j])
        g = 4.0 * 5.670374419e-8 * t * t * t * AF[k]
        owned = add_pair_heat(q, conductance, i, j, n_owned, heat, g)
        dx = x[i, 0] - x[j, 0] - shift[pair_code[k], 0]
        dy = x[i, 1] - x[j, 1] - shift[pair_code[k], 1]
        dz = x[i, 2] - x[j, 2] - shift[pair_code[k], 2]
        w = branch_share_in_region(x[i, 1], dy, height, b_lo, b_hi) * (1.0 if owned else 0.5)
        flux[0] += w * heat * dx
        flux[1] += w * heat * dy
        flux[2] += w * heat * dz
        total += abs(heat)
    return total


class RadiationModel:
    def __init__(self, scene):
        r, d = scene.radiation, scene.derived
        self.eps = r.emissivity
        self.points = equal_area_points(r.surface_points)
        self.cutoff = r.cutoff * d.max_diameter
        self.periodic = r.periodic_exchange
        self.update_interval, self.view_factor_interval = r.update_interval, r.view_factor_interval
        self.tolerance = r.radiosity_tolerance
        self.nlist = None
        self.builds_seen = -1
        self.updates = 0
        self.q_rad = np.zeros(0)
        self.g_rad = np.zeros(0)
        self.flux = np.zeros(3)
        self.pairs = None
        self.sweeps = 0

    def _pair_factors(self, sim):
        st, box, domain = sim.state, sim.box, sim.domain
        n = st.n_owned
        if self.nlist is None:
            self.nlist = NeighbourList(domain.frame, 0.0, self.cutoff)
        self.nlist.set_frame(domain.frame)
        # the images are those of the main list's reference (positions are wrapped only
        # at rebuilds), so the exchange can displace them with sim.pair_offset
        self.nlist.build(st.x, st.radius, n, box.lengths, sim.pair_offset)
        shift = np.empty((27, 3))
        image_shifts(box.lengths, sim.pair_offset, shift)
        row_start, other, code, forward, backward = _full_adjacency(
            n, self.nlist.start, self.nlist.partners, self.nlist.images.astype(np.int64))
        F = _row_view_factors(st.x, st.radius, n, row_start, other, code, shift, self.points, self.cutoff)
        start = self.nlist.start
        n_pairs = int(start[n])
        rows = np.repeat(np.arange(n), np.diff(start))
        cols = self.nlist.partners[:n_pairs]
        area = 4.0 * math.pi * st.radius ** 2
        f_ij = F[forward]
        f_ji = np.where(backward >= 0, F[np.maximum(backward, 0)], 0.0)
        ghost = backward < 0
        if ghost.any():       # F_ji of a ghost j was computed on j's own rank
            f_ji[ghost] = domain.exchange_pair_values(rows[ghost], cols[ghost], f_ij[ghost], st.ids)
        af = 0.5 * (area[rows] * f_ij + area[cols] * f_ji)
        codes = self.nlist.images[:n_pairs].astype(np.int64)
        keep = af > 0.0
        if not self.periodic:        # no exchange across the box faces (5.5): images and shifted ghosts out
            keep &= (codes == 13) & np.all((st.x[cols] >= 0) & (st.x[cols] < box.lengths), axis=1)
        self.pairs = (rows[keep], cols[keep], af[keep], codes[keep])

    def heat(self, sim, thermal, T_surface, q, conductance, b_lo, b_hi):
        """Add the radiative heat rates of the owned particles to q (updating them
        every `update_interval` thermal steps, the view factors every
        `view_factor_interval` updates and after every neighbour rebuild)."""
        st, box, domain = sim.state, sim.box, sim.domain
        n = st.n_owned
        rebuilt = sim.nlist.builds != self.builds_seen
        if self.updates % self.update_interval == 0 or rebuilt:
            if rebuilt or self.pairs is None or (self.updates // self.update_interval) % self.view_factor_interval == 0:
                self._pair_factors(sim)
                self.builds_seen = sim.nlist.builds
            pi, pj, af, codes = self.pairs
            emission = SIGMA * T_surface ** 4
            J = emission.copy()
            if self.eps < 1.0:
                seen = np.bincount(pi, weights=af, minlength=len(T_surface)) + np.bincount(pj, weights=af, minlength=len(T_surface))
                area = 4.0 * math.pi * st.radius ** 2
                for sweep in range(1000):
                    domain.update_ghost_values(J)
                    gathered = np.bincount(pi, weights=af * J[pj], minlength=len(J)) + \
                        np.bincount(pj, weights=af * J[pi], minlength=len(J))
                    G = (gathered + (area - seen) * J) / area
                    new = self.eps * emission + (1.0 - self.eps) * G
                    change = domain.max(float(np.max(np.abs(new[:n] - J[:n]))) if n else 0.0)
                    J[:n] = new[:n]
                    if change <= self.tolerance * domain.max(float(np.max(J[:n])) if n else 0.0):
                        break
                self.sweeps = sweep + 1
                domain.update_ghost_values(J)
            shift = np.empty((27, 3))
            image_shifts(box.lengths, sim.pair_offset, shift)
            self.q_rad = np.zeros(n)
            self.g_rad = np.zeros(n)
            self.flux = np.zeros(3)
            _exchange(pi, pj, af, J, n, st.x, shift, codes, thermal.height, b_lo, b_hi, self.q_rad, self.g_rad,
                      T_surface, self.flux)
        self.updates += 1
        if len(self.q_rad) == n:
            q += self.q_rad
            conductance += self.g_rad
