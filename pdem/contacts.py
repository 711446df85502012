"""Linear spring-dashpot contacts with a tangential history spring and Coulomb limit.

`contact_force` is the law (scalars in, force out); `pair_forces` and `wall_forces`
are the loops. History (the tangential spring u, 3 values per pair) lives in an
array aligned with the neighbour list and is carried across rebuilds by global
id pairs (`collect_history` / `restore_history`).

Conventions: n points from j to i, u is the displacement of i relative to j at
the contact, the force returned acts on i. The contact stress accumulates
r_ij (x) f_ij, compressive positive.
"""
import math

import numpy as np

from thermal.kernels import contact_conductance_at, region_weight

from .box import image_shifts
from .ids import split_pair_key, unordered_pair_key
from .jit import as_index, inline, kernel, prefetch_item
from .models import Declared, Model
from .neighbours import pair_rows


@inline
def contact_law(nx, ny, nz, delta, dvx, dvy, dvz, wx, wy, wz, meff, ux, uy, uz,
                k_n, zeta2, k_t, eta_t_ratio, mu, dt):
    """Force on i for overlap delta along n; dv = v_i - v_j at the centres,
    w = r_i omega_i + r_j omega_j, u the tangential spring. Returns (f, f_t, |f_n|,
    sliding, the new spring). Its branches are selects, so that a loop over pairs of
    it runs in SIMD lanes (contact_lanes); a spring whose normal part is zero keeps its
    length to the last bit or so (before / after of equal sums)."""
    eta_n = zeta2 * math.sqrt(k_n * meff)
    vn = dvx * nx + dvy * ny + dvz * nz
    fn = k_n * delta - eta_n * vn
    fn = fn if fn > 0.0 else 0.0            # no attraction
    # tangential slip velocity at the contact point: dv - vn n - w x n
    vtx = dvx - vn * nx - (wy * nz - wz * ny)
    vty = dvy - vn * ny - (wz * nx - wx * nz)
    vtz = dvz - vn * nz - (wx * ny - wy * nx)
    # rotate the spring into the current tangent plane, keeping its length
    un = ux * nx + uy * ny + uz * nz
    before = ux * ux + uy * uy + uz * uz
    ux -= un * nx
    uy -= un * ny
    uz -= un * nz
    after = ux * ux + uy * uy + uz * uz
    scale = math.sqrt(before / after) if after > 0.0 else 1.0
    ux = ux * scale + vtx * dt
    uy = uy * scale + vty * dt
    uz = uz * scale + vtz * dt
    eta_t = eta_t_ratio * eta_n
    ftx = -k_t * ux - eta_t * vtx
    fty = -k_t * uy - eta_t * vty
    ftz = -k_t * uz - eta_t * vtz
    ft2 = ftx * ftx + fty * fty + ftz * ftz
    limit = mu * fn
    sliding = ft2 > limit * limit
    cap = limit / math.sqrt(ft2) if sliding else 1.0
    ftx *= cap
    fty *= cap
    ftz *= cap
    # sliding: the spring stretched so that it alone would give the limited force
    held = sliding & (k_t > 0.0)
    inverse_k_t = 1.0 / k_t if k_t > 0.0 else 0.0
    ux = -(ftx + eta_t * vtx) * inverse_k_t if held else ux
    uy = -(fty + eta_t * vty) * inverse_k_t if held else uy
    uz = -(ftz + eta_t * vtz) * inverse_k_t if held else uz
    return fn * nx + ftx, fn * ny + fty, fn * nz + ftz, ftx, fty, ftz, fn, sliding, ux, uy, uz


@inline
def contact_force(nx, ny, nz, delta, dvx, dvy, dvz, wx, wy, wz, meff,
                  k_n, zeta2, k_t, eta_t_ratio, mu, dt, hist, k):
    """contact_law with the spring in hist[k], updated; returns (f, f_t, |f_n|, sliding)."""
    fx, fy, fz, ftx, fty, ftz, fn, sliding, ux, uy, uz = contact_law(
        nx, ny, nz, delta, dvx, dvy, dvz, wx, wy, wz, meff, hist[k, 0], hist[k, 1], hist[k, 2],
        k_n, zeta2, k_t, eta_t_ratio, mu, dt)
    hist[k, 0] = ux
    hist[k, 1] = uy
    hist[k, 2] = uz
    return fx, fy, fz, ftx, fty, ftz, fn, sliding


# the rows of contact_lanes' input (gathered per touching pair) and output
IN_DX, IN_DY, IN_DZ, IN_RSUM, IN_DVX, IN_DVY, IN_DVZ, IN_WX, IN_WY, IN_WZ, IN_MEFF, IN_UX, IN_UY, IN_UZ = range(14)
LANE_INPUTS = 14
OUT_FX, OUT_FY, OUT_FZ, OUT_UX, OUT_UY, OUT_UZ, OUT_R = range(7)
LANE_OUTPUTS = 7


@kernel
def contact_lanes(lanes, out, count, k_n, zeta2, k_t, eta_t_ratio, mu, dt):
    """contact_law for `count` touching pairs at once, one per column of `lanes` (rows
    IN_*: the branch vector d = x_i - x_j, r_i + r_j, dv, w, the reduced mass and the
    spring u) into `out` (rows OUT_*: the force on i, the new spring and the distance),
    in SIMD lanes (4x the law pair by pair). With three more output rows LLVM no longer
    vectorises it, so the torque's n x f_t = n x f is left to the caller."""
    for m in range(count):
        dx, dy, dz = lanes[IN_DX, m], lanes[IN_DY, m], lanes[IN_DZ, m]
        r = math.sqrt(dx * dx + dy * dy + dz * dz)
        inv = 1.0 / r
        fx, fy, fz, _, _, _, _, _, ux, uy, uz = contact_law(
            dx * inv, dy * inv, dz * inv, lanes[IN_RSUM, m] - r,
            lanes[IN_DVX, m], lanes[IN_DVY, m], lanes[IN_DVZ, m], lanes[IN_WX, m], lanes[IN_WY, m], lanes[IN_WZ, m],
            lanes[IN_MEFF, m], lanes[IN_UX, m], lanes[IN_UY, m], lanes[IN_UZ, m], k_n, zeta2, k_t, eta_t_ratio, mu, dt)
        out[OUT_FX, m] = fx
        out[OUT_FY, m] = fy
        out[OUT_FZ, m] = fz
        out[OUT_UX, m] = ux
        out[OUT_UY, m] = uy
        out[OUT_UZ, m] = uz
        out[OUT_R, m] = r


ALL_ROWS, ROWS_WITHOUT_GHOSTS, ROWS_WITH_GHOSTS = 0, 1, 2   # the rows a force pass walks


@kernel
def pair_segments_by_ghost_partners(nbr_start, nbr_j, n_owned):
    """The listed pairs of the rows without a ghost partner (j >= n_owned) and of those
    with one, each as ranges [first, stop) of consecutive pairs ((m, 2) arrays): the
    two halves of a pass around the arrival of the ghosts' positions."""
    n = nbr_start.shape[0] - 1
    ranges = (np.empty((n, 2), dtype=np.int64), np.empty((n, 2), dtype=np.int64))
    count = np.zeros(2, dtype=np.int64)
    for i in range(n):
        side = 0
        for k in range(nbr_start[i], nbr_start[i + 1]):
            if nbr_j[k] >= n_owned:
                side = 1
                break
        out, m = ranges[side], count[side]
        if nbr_start[i + 1] == nbr_start[i]:
            continue
        if m and out[m - 1, 1] == nbr_start[i]:       # the row continues the last range
            out[m - 1, 1] = nbr_start[i + 1]
        else:
            out[m, 0], out[m, 1] = nbr_start[i], nbr_start[i + 1]
            count[side] = m + 1
    return ranges[0][:count[0]].copy(), ranges[1][:count[1]].copy()


CONTACT_CHUNK = 256     # listed pairs tested per chunk: its touching pairs' lanes stay in the first cache level
NEAR_OFF, NEAR_BUILD, NEAR_USE = 0, 1, 2      # pair_forces' near_mode
NEAR_MARGIN_OF_SKIN = 0.1     # the near list's margin, of the neighbour skin
NEAR_SHORTEST = 3             # steps a near list must last to be worth making (one costs ~10 % of a pass)


@kernel
def pair_forces(x, v, omega, radius, mass, n_owned, pair_row, nbr_j, nbr_image, segments, hist, touching, force,
                torque, box, offset, vshift, k_n, zeta2, k_t, eta_t_ratio, mu, dt,
                stress, with_stress, with_heat, T_surface, heat_params, q, conductance, flux, near, near_mode, margin):
    """Adds pair forces and torques on owned particles (force, torque zeroed by the
    caller); returns the number of touching pairs and the largest overlap as a
    fraction of the smaller diameter of its pair (the health guard reads it). Contacts that opened get their
    history cleared. Partner j is taken at its image nbr_image[k] fixed at the last
    rebuild (positions are wrapped only then), displaced with the current
    Lees-Edwards offset. A pair with a ghost is computed on both ranks, each
    updating only its own particle and counting half of the pair in the sums.
    touching[k]: pair k touched at the last pass (one byte per pair: an open pair reads
    it instead of its 24-byte spring, which made the list walk twice as long).
    with_heat: contact conduction of the touching pairs too, where their geometry
    already is (the thermal step does not walk the list again): Q_ij =
    G (T_s,j - T_s,i) into i (thermal.kernels.contact_conductance_at; heat_params = lambda,
    height, b_lo, b_hi) added to q, G to conductance (for the coupling check), and
    flux += w Q_ij r_ij with w the share of the branch inside region B, halved for a
    ghost partner (the volume average of the conductive flux over region B), with the
    stress only: both are the sampled step's.
    segments: the ranges [first, stop) of listed pairs to walk (all of them, or the rows
    without a ghost partner while the ghosts' positions travel, then those with one:
    the two passes add up to one); pair_row[k] is the row (particle i) of pair k.
    In two phases per chunk of listed pairs: a test of every pair without a branch
    (which pairs touch, which opened), then the touching pairs alone. A sixth of the
    listed pairs touch, scattered along the list, and rows hold three or four pairs:
    a walk row by row, contacts inline, mispredicted the end of nearly every row and
    nearly every contact.
    near, near_mode: the listed pairs whose surfaces were within `margin` of touching
    when the near list was made (Simulation.near_mode_of_step says when it stays valid): with
    NEAR_BUILD the walk of `segments` also writes them into `near` (the count is
    returned), with NEAR_USE it walks near[segments[0, 0]:segments[0, 1]] instead of
    the list (a half of the listed pairs, in the same order: the same sums to the bit)
    and prefetches what phase 2 reads and writes of each of them, NEAR_OFF neither."""
    use_near = near_mode == NEAR_USE
    build_near = near_mode == NEAR_BUILD
    n_near = 0
    touched = np.empty(CONTACT_CHUNK, dtype=np.int64)
    # rows padded off a multiple of 4 kB: rows 4 kB apart fall in one set of the first
    # cache level (512 pairs per chunk unpadded took 45 % longer than 256)
    lanes = np.empty((LANE_INPUTS, CONTACT_CHUNK + 8))
    out = np.empty((LANE_OUTPUTS, CONTACT_CHUNK + 8))
    lam, height, b_lo, b_hi = heat_params[0], heat_params[1], heat_params[2], heat_params[3]
    hx = hy = hz = 0.0
    contacts = 0.0
    worst = 0.0
    shift = np.empty((27, 3))
    image_shifts(box, offset, shift)
    owned_rows = as_index(n_owned)
    for segment in range(segments.shape[0]):
        for first in range(segments[segment, 0], segments[segment, 1], CONTACT_CHUNK):
            stop = min(first + CONTACT_CHUNK, segments[segment, 1])
            # phase 1: which pairs touch (no branch but where a contact is made or opened)
            found = 0
            for c in range(first, stop):
                if use_near:
                    k, i, j, code = (as_index(near[0, c]), as_index(near[1, c]), as_index(near[2, c]),
                                     as_index(near[3, c]))
                else:
                    k, i, j, code = as_index(c), as_index(pair_row[c]), as_index(nbr_j[c]), as_index(nbr_image[c])
                dx = x[i, 0] - x[j, 0] - shift[code, 0]
                dy = x[i, 1] - x[j, 1] - shift[code, 1]
                dz = x[i, 2] - x[j, 2] - shift[code, 2]
                rsum = radius[i] + radius[j]
                d2 = dx * dx + dy * dy + dz * dz
                hit = d2 < rsum * rsum
                if use_near:      # what phase 2 reads of a touching pair, started now (no branch: a third touch)
                    prefetch_item(v, j)
                    prefetch_item(omega, j)
                    prefetch_item(hist, k)
                    prefetch_item(force, j)
                    prefetch_item(torque, j)
                if build_near:
                    reach = rsum + margin
                    near[0, n_near] = k
                    near[1, n_near] = i
                    near[2, n_near] = j
                    near[3, n_near] = code
                    n_near += d2 < reach * reach
                touched[found] = k
                found += hit
                if touching[k] != hit:          # a contact made or opened: a few pairs in a thousand per step
                    touching[k] = hit
                    if not hit:
                        hist[k, 0] = 0.0
                        hist[k, 1] = 0.0
                        hist[k, 2] = 0.0
            # phase 2: the touching pairs, gathered into lanes, the law across them, scattered
            for m in range(found):
                k = as_index(touched[m])
                i = as_index(pair_row[k])
                j = as_index(nbr_j[k])
                code = as_index(nbr_image[k])
                ri, rj, mi, mj = radius[i], radius[j], mass[i], mass[j]
                lanes[IN_DX, m] = x[i, 0] - x[j, 0] - shift[code, 0]
                lanes[IN_DY, m] = x[i, 1] - x[j, 1] - shift[code, 1]
                lanes[IN_DZ, m] = x[i, 2] - x[j, 2] - shift[code, 2]
                lanes[IN_RSUM, m] = ri + rj
                lanes[IN_DVX, m] = v[i, 0] - v[j, 0] - (np.int64(code // 3 % 3) - 1) * vshift
                lanes[IN_DVY, m] = v[i, 1] - v[j, 1]
                lanes[IN_DVZ, m] = v[i, 2] - v[j, 2]
                lanes[IN_WX, m] = ri * omega[i, 0] + rj * omega[j, 0]
                lanes[IN_WY, m] = ri * omega[i, 1] + rj * omega[j, 1]
                lanes[IN_WZ, m] = ri * omega[i, 2] + rj * omega[j, 2]
                lanes[IN_MEFF, m] = mi * mj / (mi + mj)
                lanes[IN_UX, m] = hist[k, 0]
                lanes[IN_UY, m] = hist[k, 1]
                lanes[IN_UZ, m] = hist[k, 2]
            contact_lanes(lanes, out, found, k_n, zeta2, k_t, eta_t_ratio, mu, dt)
            for m in range(found):
                k = as_index(touched[m])
                i = as_index(pair_row[k])
                j = as_index(nbr_j[k])
                ri, rj = radius[i], radius[j]
                hist[k, 0] = out[OUT_UX, m]
                hist[k, 1] = out[OUT_UY, m]
                hist[k, 2] = out[OUT_UZ, m]
                dx, dy, dz = lanes[IN_DX, m], lanes[IN_DY, m], lanes[IN_DZ, m]
                r = out[OUT_R, m]
                owned = j < owned_rows
                weight = 1.0 if owned else 0.5
                contacts += weight
                smaller = 2.0 * min(ri, rj)
                if ri + rj - r > worst * smaller:
                    worst = (ri + rj - r) / smaller
                fx, fy, fz = out[OUT_FX, m], out[OUT_FY, m], out[OUT_FZ, m]
                inv = 1.0 / r
                nx, ny, nz = dx * inv, dy * inv, dz * inv
                # torque = (-r n) x f_t on both spheres; n x f_t = n x f (f - f_t is along n)
                cx = ny * fz - nz * fy
                cy = nz * fx - nx * fz
                cz = nx * fy - ny * fx
                if with_heat:
                    # the squared distance itself: (r_i + r_j)^2 - d^2 cancels, r * r would round it
                    g = contact_conductance_at(dx * dx + dy * dy + dz * dz, inv * inv, ri, rj, lam)
                    heat = g * (T_surface[j] - T_surface[i])
                    q[i] += heat
                    conductance[i] += g
                    if owned:
                        q[j] -= heat
                        conductance[j] += g
                    if with_stress:          # a diagnostic: only on the steps that are sampled
                        w = region_weight(x[i, 1], dy, height, b_lo, b_hi) * weight * heat
                        hx += w * dx
                        hy += w * dy
                        hz += w * dz
                force[i, 0] += fx
                force[i, 1] += fy
                force[i, 2] += fz
                torque[i, 0] -= ri * cx
                torque[i, 1] -= ri * cy
                torque[i, 2] -= ri * cz
                if owned:
                    force[j, 0] -= fx
                    force[j, 1] -= fy
                    force[j, 2] -= fz
                    torque[j, 0] -= rj * cx
                    torque[j, 1] -= rj * cy
                    torque[j, 2] -= rj * cz
                if with_stress:
                    wx, wy, wz = weight * dx, weight * dy, weight * dz
                    stress[0, 0] += wx * fx
                    stress[0, 1] += wx * fy
                    stress[0, 2] += wx * fz
                    stress[1, 0] += wy * fx
                    stress[1, 1] += wy * fy
                    stress[1, 2] += wy * fz
                    stress[2, 0] += wz * fx
                    stress[2, 1] += wz * fy
                    stress[2, 2] += wz * fz
    flux[0] += hx
    flux[1] += hy
    flux[2] += hz
    return contacts, worst, n_near


@kernel
def wall_forces(x, v, omega, radius, mass, n_owned, wall_hist, force, torque, height, wall_speed,
                k_n, zeta2, k_t, eta_t_ratio, mu, dt, wall_force, stress, with_stress):
    """Flat walls y = 0 (moving at -U along x) and y = H (+U), infinite mass, same law.
    wall_hist[i, w] is the spring of particle i on wall w; wall_force[w] receives the
    force the particles exert on wall w. Returns the number of wall contacts and the
    largest overlap as a fraction of the diameter."""
    contacts = 0
    worst = 0.0
    for i in range(n_owned):
        ri = radius[i]
        for w in range(2):
            if w == 0:
                gap = x[i, 1]
                ny = 1.0          # n points from the wall into the particle
                uw = -wall_speed
            else:
                gap = height - x[i, 1]
                ny = -1.0
                uw = wall_speed
            delta = ri - gap
            if delta <= 0.0:
                if wall_hist[i, w, 0] != 0.0 or wall_hist[i, w, 1] != 0.0 or wall_hist[i, w, 2] != 0.0:
                    wall_hist[i, w, 0] = 0.0
                    wall_hist[i, w, 1] = 0.0
                    wall_hist[i, w, 2] = 0.0
                continue
            contacts += 1
            if delta > worst * 2.0 * ri:
                worst = delta / (2.0 * ri)
            hist = wall_hist[i]
            fx, fy, fz, ftx, fty, ftz, _, _ = contact_force(
                0.0, ny, 0.0, delta, v[i, 0] - uw, v[i, 1], v[i, 2],
                ri * omega[i, 0], ri * omega[i, 1], ri * omega[i, 2],
                mass[i], k_n, zeta2, k_t, eta_t_ratio, mu, dt, hist, w)
            force[i, 0] += fx
            force[i, 1] += fy
            force[i, 2] += fz
            # torque (-r n) x f_t with n = (0, ny, 0)
            torque[i, 0] -= ri * (ny * ftz)
            torque[i, 2] -= ri * (-ny * ftx)
            wall_force[w, 0] -= fx
            wall_force[w, 1] -= fy
            wall_force[w, 2] -= fz
            if with_stress:  # branch vector from the contact point on the wall to the centre
                stress[1, 0] += gap * ny * fx
                stress[1, 1] += gap * ny * fy
                stress[1, 2] += gap * ny * fz
    return contacts, worst


@kernel
def collect_history(nbr_start, nbr_j, hist, ids):
    """Touching pairs' springs as (id_i, id_j, u) for the next rebuild."""
    n = nbr_start.shape[0] - 1
    count = 0
    for k in range(nbr_start[n]):
        if hist[k, 0] != 0.0 or hist[k, 1] != 0.0 or hist[k, 2] != 0.0:
            count += 1
    id_a = np.empty(count, dtype=np.int64)
    id_b = np.empty(count, dtype=np.int64)
    u = np.empty((count, 3))
    m = 0
    for i in range(n):
        for k in range(nbr_start[i], nbr_start[i + 1]):
            if hist[k, 0] != 0.0 or hist[k, 1] != 0.0 or hist[k, 2] != 0.0:
                id_a[m] = ids[i]
                id_b[m] = ids[nbr_j[k]]
                u[m, 0] = hist[k, 0]
                u[m, 1] = hist[k, 1]
                u[m, 2] = hist[k, 2]
                m += 1
    return id_a, id_b, u


@kernel
def springs_set(hist, n_pairs):
    """1 for each of the first n_pairs pairs whose spring is not zero, else 0."""
    out = np.empty(n_pairs, dtype=np.uint8)
    for k in range(n_pairs):
        out[k] = (hist[k, 0] != 0.0) | (hist[k, 1] != 0.0) | (hist[k, 2] != 0.0)
    return out


@kernel
def _id_lookup(ids):
    """index_of[id - lowest] for compact id ranges (the usual case); empty otherwise."""
    if ids.shape[0] == 0:          # a rank that owns no particles and sees no ghosts
        return 0, np.empty(0, dtype=np.int64)
    lowest, highest = ids.min(), ids.max()
    if highest - lowest > 4 * ids.shape[0] + 16:
        return lowest, np.empty(0, dtype=np.int64)
    index_of = np.full(highest - lowest + 1, -1, dtype=np.int64)
    for i in range(ids.shape[0]):
        index_of[ids[i] - lowest] = i
    return lowest, index_of


@kernel
def restore_history(id_a, id_b, u, ids, nbr_start, nbr_j, hist):
    """Put each saved spring back on its pair in the new list (either orientation:
    u of (j, i) is -u of (i, j)). Returns how many pairs were not found."""
    n_rows = nbr_start.shape[0] - 1
    lowest, index_of = _id_lookup(ids)
    dense = index_of.shape[0] > 0
    order = np.empty(0, dtype=np.int64)
    sorted_ids = np.empty(0, dtype=np.int64)
    if not dense:
        order = np.argsort(ids)
        sorted_ids = ids[order]
    lost = 0
    for m in range(id_a.shape[0]):
        found = False
        for flip in range(2):
            a = id_a[m] if flip == 0 else id_b[m]
            b = id_b[m] if flip == 0 else id_a[m]
            i = -1
            if dense:
                if 0 <= a - lowest < index_of.shape[0]:
                    i = index_of[a - lowest]
            else:
                p = np.searchsorted(sorted_ids, a)
                if p < sorted_ids.shape[0] and sorted_ids[p] == a:
                    i = order[p]
            if i < 0 or i >= n_rows:
                continue
            sign = 1.0 if flip == 0 else -1.0
            for k in range(nbr_start[i], nbr_start[i + 1]):
                if ids[nbr_j[k]] == b:
                    hist[k, 0] = sign * u[m, 0]
                    hist[k, 1] = sign * u[m, 1]
                    hist[k, 2] = sign * u[m, 2]
                    found = True
                    break
            if found:
                break
        if not found:
            lost += 1
    return lost


def _canonical_springs(id_a, id_b, u):
    """Springs keyed by unordered id pair; u is that of the smaller id relative to the
    larger (negation is exact, so nothing changes in the trajectory)."""
    flip = id_a > id_b
    u = u.copy()
    u[flip] *= -1.0
    return unordered_pair_key(id_a, id_b), u


_NO_HEAT = (np.zeros(0), np.zeros(4), np.zeros(0), np.zeros(0), np.zeros(3))
_NO_SEGMENTS = np.zeros((0, 2), dtype=np.int64)
_NO_NEAR = np.zeros((4, 0), dtype=np.int32)


class ContactHistory(Model):
    """Particle-particle contacts: the tangential springs, aligned with the neighbour
    list and carried by id pair across rebuilds, migrations and restarts."""
    name, phase = "contacts", "force"

    def __init__(self, sim):
        c, d = sim.scene.contact, sim.scene.derived
        self.params = (d.k_n, 2.0 * d.damping_ratio, d.k_t, c.tangential_damping_ratio, c.friction)
        self.hist = np.zeros((0, 3))
        self.touching = np.zeros(0, dtype=np.uint8)     # per pair of the list: touched at the last pass
        self.stress = np.zeros((3, 3))
        self.n_contacts = 0.0
        self.worst_overlap = 0.0
        self.lost = 0            # springs whose pair was not found again at a rebuild (diagnostic)
        self.pair_row = np.zeros(0, dtype=np.int32)          # the row of each listed pair (set at adopt)
        self.segments = (_NO_SEGMENTS,) * 3                   # pairs of all rows, without, with a ghost partner
        self._heat = None
        # the near list (pair_forces' near): per kind of rows (all, without, with a ghost
        # partner), the pairs within near_margin of touching when made, as (pair, row,
        # partner, image) columns, walked in order; a tenth of the skin: two in three
        # listed pairs in the peers' scene are farther, and it is made again every ~13 steps
        self.near_margin = NEAR_MARGIN_OF_SKIN * sim.nlist.skin
        self.near = [np.zeros((4, 0), dtype=np.int32) for _ in range(3)]
        self.near_segments = [np.zeros((1, 2), dtype=np.int64) for _ in range(3)]
        self.near_builds = 0
        self.last_near_mode = NEAR_OFF       # of the last pass (a diagnostic)

    def declare(self, sim):
        nlist, ids = sim.nlist, sim.state.ids
        if self.hist.shape[0]:
            keys, u = _canonical_springs(*collect_history(nlist.start, nlist.partners, self.hist, ids))
        else:
            keys, u = np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        return Declared(pairs={"springs": (keys, u)}, scalars={"lost": self.lost})

    def restore(self, scalars, accumulators):
        self.lost = int(scalars["lost"])

    def adopt(self, sim, fields, pairs):
        nlist = sim.nlist
        if self.hist.shape[0] != len(nlist.partners):
            self.hist = np.zeros((len(nlist.partners), 3))
        else:
            self.hist[:nlist.n_pairs] = 0.0        # the pairs beyond the list's are never read
        keys, u = pairs["springs"]
        lo, hi = split_pair_key(keys)
        self.lost += restore_history(lo, hi, u, sim.state.ids, nlist.start, nlist.partners, self.hist)
        # a pair with no spring needs no clearing when it opens, whether it touched or not
        self.touching = springs_set(self.hist, nlist.n_pairs)
        self.pair_row = pair_rows(nlist.start)
        every = np.array([[0, nlist.start[-1]]], dtype=np.int64)
        self.segments = (every, *pair_segments_by_ghost_partners(nlist.start, nlist.partners, sim.state.n_owned))
        for rows in range(3):          # made by the next step's pass (Simulation.near_mode_of_step)
            self.near_segments[rows][0, 1] = 0

    def forces(self, sim, with_stress, rows=ALL_ROWS):
        """rows=ROWS_WITHOUT_GHOSTS then ROWS_WITH_GHOSTS: the step's pass in two
        halves, around the arrival of the ghosts' positions."""
        st, box, nl = sim.state, sim.box, sim.nlist
        k_n, zeta2, k_t, eta_t_ratio, mu = self.params
        segments = self.segments[rows]
        if rows == ROWS_WITH_GHOSTS and not len(segments):
            return
        if rows != ROWS_WITH_GHOSTS:
            if with_stress:
                self.stress[:] = 0.0
            self._heat = sim.thermal.contact_heat_targets(sim, with_stress) if sim.thermal is not None else None
        with_heat = self._heat is not None
        T_surface, heat_params, q, conductance, flux = self._heat if with_heat else _NO_HEAT
        near_mode, near = sim.near_mode, _NO_NEAR
        if near_mode == NEAR_BUILD:
            near = self.near[rows]
            walked = int(np.sum(segments[:, 1] - segments[:, 0]))
            if near.shape[1] < walked:     # room for all the pairs it walks, a fifth more to grow into
                near = self.near[rows] = np.empty((4, walked + walked // 5 + 16), dtype=np.int32)
        elif near_mode == NEAR_USE:
            near, segments = self.near[rows], self.near_segments[rows]
        contacts, worst, n_near = pair_forces(
            st.x, st.v, st.omega, st.radius, st.mass, st.n_owned, self.pair_row, nl.partners, nl.images, segments,
            self.hist, self.touching, sim.force, sim.torque, box.lengths, sim.pair_offset, box.vshift,
            k_n, zeta2, k_t, eta_t_ratio, mu, sim.dt, self.stress, with_stress,
            with_heat, T_surface, heat_params, q, conductance, flux, near, near_mode, self.near_margin)
        if near_mode == NEAR_BUILD:
            self.near_segments[rows][0, 1] = n_near
            self.near_builds += rows != ROWS_WITH_GHOSTS
        self.last_near_mode = near_mode
        if rows == ROWS_WITH_GHOSTS:
            self.n_contacts += contacts
            self.worst_overlap = max(self.worst_overlap, worst)
        else:
            self.n_contacts, self.worst_overlap = contacts, worst


class Walls(Model):
    """Flat moving walls at y = 0 and y = H: a spring per particle and wall."""
    name, phase = "walls", "force"

    def __init__(self, sim):
        c, d = sim.scene.contact, sim.scene.derived
        self.params = (d.k_n, 2.0 * d.damping_ratio, d.k_t, c.tangential_damping_ratio, d.wall_friction)
        self.hist = np.zeros((sim.state.n_owned, 2, 3))
        self.force = np.zeros((2, 3))
        self._unsampled = np.zeros((2, 3))      # where the wall force goes between samples
        self.n_contacts = 0
        self.worst_overlap = 0.0

    def declare(self, sim):
        return Declared(fields={"springs": self.hist[:sim.state.n_owned]})

    def adopt(self, sim, fields, pairs):
        self.hist = fields["springs"]

    def forces(self, sim, with_stress, rows=ALL_ROWS):
        if rows == ROWS_WITH_GHOSTS:             # the walls need no ghosts
            return
        st, box = sim.state, sim.box
        k_n, zeta2, k_t, eta_t_ratio, mu = self.params
        if with_stress:
            self.force[:] = 0.0
        self.n_contacts, self.worst_overlap = wall_forces(
            st.x, st.v, st.omega, st.radius, st.mass, st.n_owned, self.hist, sim.force, sim.torque,
            box.lengths[1], box.wall_velocity, k_n, zeta2, k_t, eta_t_ratio, mu, sim.dt,
            self.force if with_stress else self._unsampled, sim.contacts.stress, with_stress)
