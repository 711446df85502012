"""Particle-particle view factors by the corrected solid angle with nearest-first
shadowing (dissertation 5.10-5.26).

For particle i and a neighbour j at centre distance D, sin phi = r_j / D and the
corrected half-angle is phi* = phi + a exp(b S), S = (D - r_i - r_j) / r_j (5.21-5.24).
The unshadowed view factor is the cap fraction (1 - cos phi*) / 2, taken
analytically (within 1.2 % of the exact two-sphere value for S <= 6). The N_p
surface points of i (equal-area rings, 5.10-5.20) only apportion what nearer
neighbours hide: of the points inside j's cap, the fraction not already marked by
a nearer neighbour scales the cap fraction. Marking by points alone would err by
up to +-45 % at N_p = 400 depending on how the pair sits against the point rings.
"""
import math

import numpy as np
import scipy.sparse

from pdem.jit import inline, kernel

CORRECTION_A = 0.03407
CORRECTION_B = -1.965


def equal_area_points(count):
    """Unit vectors of N_p equal-area points on a sphere (5.10-5.20, radius 1)."""
    area = 4.0 * math.pi / count
    d_equal = math.sqrt(area)
    m_theta = max(1, int(round(math.pi / d_equal)))
    d_theta = math.pi / m_theta
    d_phi = area / d_theta
    points = []
    for m in range(m_theta):
        theta = math.pi * (m + 0.5) / m_theta
        m_phi = max(1, int(round(2.0 * math.pi * math.sin(theta) / d_phi)))
        for k in range(m_phi):
            phi = 2.0 * math.pi * k / m_phi
            points.append((math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)))
    return np.array(points)


@kernel
def cap_fraction(distance, r_i, r_j):
    """(1 - cos phi*) / 2 of the corrected solid angle of j seen from i's centre."""
    s = (distance - r_i - r_j) / r_j
    phi = math.asin(min(1.0, r_j / distance)) if distance > r_j else 0.5 * math.pi
    phi_star = min(phi + CORRECTION_A * math.exp(CORRECTION_B * s), 0.5 * math.pi)
    return 0.5 * (1.0 - math.cos(phi_star)), math.cos(phi_star)


def point_rings(points):
    """Ring layout of equal-area points (rings of one polar angle, the k-th point of
    a ring of m at azimuth 2 pi k / m): ring starts and (polar angle, its cosine, its
    sine) per ring, so a cap only visits the rings and azimuths it can reach."""
    z = points[:, 2]
    starts = np.concatenate(([0], np.nonzero(np.diff(z) != 0.0)[0] + 1, [len(z)])).astype(np.int64)
    theta = np.arccos(np.clip(z[starts[:-1]], -1.0, 1.0))
    assert np.all(np.diff(theta) > 0)
    return starts, np.stack([theta, np.cos(theta), np.sin(theta)], axis=1)


@inline
def visible_share(points, ring_start, ring_theta, taken, ux, uy, uz, cos_star):
    """Share of the points inside the cap (direction u, half-angle with cosine
    cos_star) not taken by a nearer neighbour; marks them taken and returns
    (share, points newly taken). A cap narrower than the point spacing is decided by
    its nearest point. Only rings within the cap's polar reach and, in each, the
    azimuths within reach (one point of margin) are tested, each by the same dot
    product as a scan of all points would use."""
    inside = 0
    free = 0
    half = math.acos(min(1.0, max(-1.0, cos_star)))
    theta_u = math.acos(min(1.0, max(-1.0, uz)))
    phi_u = math.atan2(uy, ux)
    sin_u = math.sqrt(ux * ux + uy * uy)
    # rings by increasing polar angle: those within the cap's polar reach
    m_lo = np.searchsorted(ring_theta[:, 0], theta_u - half - 1e-9)
    m_hi = np.searchsorted(ring_theta[:, 0], theta_u + half + 1e-9)
    for m in range(m_lo, m_hi):
        first, count = ring_start[m], ring_start[m + 1] - ring_start[m]
        k_lo, k_hi = 0, count - 1
        across = ring_theta[m, 2] * sin_u
        if across > 1e-12:
            c = (cos_star - ring_theta[m, 1] * uz) / across
            if c < 1.0 + 1e-9 and c > -1.0:
                reach = math.acos(min(1.0, c))
                step = 2.0 * math.pi / count
                lo = int(math.floor((phi_u - reach) / step)) - 1
                hi = int(math.ceil((phi_u + reach) / step)) + 1
                if hi - lo + 1 < count:
                    k_lo, k_hi = lo, hi
            elif c >= 1.0 + 1e-9:
                continue
        for kk in range(k_lo, k_hi + 1):
            p = first + (kk % count)
            dot = points[p, 0] * ux + points[p, 1] * uy + points[p, 2] * uz
            if dot > cos_star:
                inside += 1
                if not taken[p]:
                    free += 1
                    taken[p] = True
    if inside == 0:
        best, best_dot = 0, -2.0
        for p in range(points.shape[0]):
            dot = points[p, 0] * ux + points[p, 1] * uy + points[p, 2] * uz
            if dot > best_dot:
                best, best_dot = p, dot
        if taken[best]:
            return 0.0, 0
        taken[best] = True
        return 1.0, 1
    return free / inside, free


@kernel
def _marked_view_factors(x, radius, points, ring_start, ring_theta, cutoff, box, images):
    """Rows (i, j, F) of every particle's view factors, images of j summed later."""
    n = x.shape[0]
    rows = [0]
    cols = [0]
    vals = [0.0]
    rows.pop()
    cols.pop()
    vals.pop()
    taken = np.zeros(points.shape[0], dtype=np.bool_)
    capacity = n * images.shape[0]
    cand_j = np.empty(capacity, dtype=np.int64)
    cand_d = np.empty(capacity)
    cand_u = np.empty((capacity, 4))
    for i in range(n):
        m = 0
        for j in range(n):
            for a in range(images.shape[0]):
                if j == i and images[a, 0] == 0 and images[a, 1] == 0 and images[a, 2] == 0:
                    continue
                dx = x[j, 0] + images[a, 0] * box[0] - x[i, 0]
                dy = x[j, 1] + images[a, 1] * box[1] - x[i, 1]
                dz = x[j, 2] + images[a, 2] * box[2] - x[i, 2]
                dist = math.sqrt(dx * dx + dy * dy + dz * dz)
                if dist > cutoff or dist == 0.0:
                    continue
                cand_j[m] = j
                cand_d[m] = dist - radius[i] - radius[j]     # nearest surface first
                cand_u[m, 0] = dx / dist
                cand_u[m, 1] = dy / dist
                cand_u[m, 2] = dz / dist
                cand_u[m, 3] = dist
                m += 1
        order = np.argsort(cand_d[:m])
        taken[:] = False
        untaken = points.shape[0]
        for c in order:
            if untaken == 0:          # every point marked: farther neighbours are hidden
                break
            j = cand_j[c]
            ux, uy, uz, dist = cand_u[c, 0], cand_u[c, 1], cand_u[c, 2], cand_u[c, 3]
            f, cos_star = cap_fraction(dist, radius[i], radius[j])
            visible, marked = visible_share(points, ring_start, ring_theta, taken, ux, uy, uz, cos_star)
            untaken -= marked
            if visible > 0.0:
                rows.append(i)
                cols.append(j)
                vals.append(f * visible)
    return rows, cols, vals


def view_factors(positions, radii, *, surface_points=400, cutoff=None, box=None):
    """View factors F[i, j] (scipy.sparse.csr_matrix) from particle i to particle j,
    summed over all periodic images of j that i sees within `cutoff` (largest
    centre-to-centre distance; None: three times the largest diameter). box: the
    periodic box lengths, or None for no periodic images."""
    x = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
    r = np.ascontiguousarray(radii, dtype=np.float64).reshape(-1)
    cutoff = float(cutoff) if cutoff is not None else 3.0 * 2.0 * float(r.max())
    if box is None:
        lengths = np.ones(3)
        images = np.zeros((1, 3))
    else:
        lengths = np.asarray(box, dtype=np.float64)
        reach = [int(math.ceil(cutoff / length)) for length in lengths]
        grid = np.meshgrid(*[np.arange(-k, k + 1) for k in reach], indexing="ij")
        images = np.stack([g.ravel() for g in grid], axis=1).astype(np.float64)
    if surface_points not in _POINTS:
        points = equal_area_points(surface_points)
        _POINTS[surface_points] = (points, *point_rings(points))
    rows, cols, vals = _marked_view_factors(x, r, *_POINTS[surface_points], cutoff, lengths, images)
    n = len(r)
    return scipy.sparse.csr_matrix((np.array(vals, dtype=np.float64), (np.array(rows, dtype=np.int64),
                                    np.array(cols, dtype=np.int64))), shape=(n, n))


_POINTS = {}
