"""Monte-Carlo ray tracing of view factors between spheres: the reference the radiation
tests compare with, independent of the marking algorithm. Rays leave uniformly
distributed surface points of sphere i in cosine-weighted directions; the first
sphere each ray hits receives it. One compiled loop over the rays (numba; the
array-per-chunk version took 13 s for the three-sphere references and 18 s for the
dense bed's two rows of the suite)."""
import math

import numpy as np
from numba import njit


@njit(cache=True)
def _trace(c, r, i, n_rays, seed, floor, with_floor, hits):
    """hits[j] += the rays of sphere i whose first hit is sphere j; returns those whose
    first hit is the plane y = floor (with_floor)."""
    np.random.seed(seed)
    plane = 0
    for _ in range(n_rays):
        # a uniform surface point: z uniform in [-1, 1] and the azimuth uniform (Archimedes)
        nz = 2.0 * np.random.random() - 1.0
        phi = 2.0 * math.pi * np.random.random()
        ring = math.sqrt(max(0.0, 1.0 - nz * nz))
        nx, ny = ring * math.cos(phi), ring * math.sin(phi)
        ox, oy, oz = c[i, 0] + r[i] * nx, c[i, 1] + r[i] * ny, c[i, 2] + r[i] * nz
        u1, u2 = np.random.random(), np.random.random()
        rr, th = math.sqrt(u1), 2.0 * math.pi * u2
        # t1 = normal x a with a = x unless the normal is near x, then y
        if abs(nx) < 0.9:
            t1x, t1y, t1z = 0.0, nz, -ny
        else:
            t1x, t1y, t1z = -nz, 0.0, nx
        norm = math.sqrt(t1x * t1x + t1y * t1y + t1z * t1z)
        t1x, t1y, t1z = t1x / norm, t1y / norm, t1z / norm
        t2x, t2y, t2z = ny * t1z - nz * t1y, nz * t1x - nx * t1z, nx * t1y - ny * t1x
        along_t1, along_t2, up = rr * math.cos(th), rr * math.sin(th), math.sqrt(1.0 - u1)
        dx = along_t1 * t1x + along_t2 * t2x + up * nx
        dy = along_t1 * t1y + along_t2 * t2y + up * ny
        dz = along_t1 * t1z + along_t2 * t2z + up * nz
        best, who = np.inf, -1
        if with_floor and dy < 0.0:      # the plane first: a sphere nearer along the ray takes the ray from it
            best, who = (floor - oy) / dy, r.shape[0]
        for j in range(r.shape[0]):
            if j == i:
                continue
            px, py, pz = ox - c[j, 0], oy - c[j, 1], oz - c[j, 2]
            b = px * dx + py * dy + pz * dz
            disc = b * b - (px * px + py * py + pz * pz - r[j] * r[j])
            if disc > 0.0:
                t = -b - math.sqrt(disc)
                if 1e-12 < t < best:
                    best, who = t, j
        if who == r.shape[0]:
            plane += 1
        elif who >= 0:
            hits[who] += 1.0
    return plane


def ray_trace(centers, radii, i, n_rays, seed=1, floor=None):
    """Fraction of cosine-distributed rays from sphere i whose first hit is each sphere;
    floor: a plane y = floor takes part too, and (fractions, the plane's) is returned."""
    c = np.ascontiguousarray(centers, dtype=float)
    r = np.ascontiguousarray(radii, dtype=float)
    hits = np.zeros(len(r))
    plane = _trace(c, r, int(i), int(n_rays), int(seed), 0.0 if floor is None else float(floor), floor is not None, hits)
    return hits / n_rays if floor is None else (hits / n_rays, plane / n_rays)


def ray_trace_in_periodic_bed(x, radii, box, i, n_rays, cutoff=3.0, blockers=4.0):
    """Per particle, the fraction of i's rays that first hit one of its periodic images
    within `cutoff` (centre distance) of i; every image within `blockers` can block,
    so rays passing beyond the cutoff count for no one (what the cutoff lets escape)."""
    x, radii, box = np.asarray(x, float), np.asarray(radii, float), np.asarray(box, float)
    centres, rad, owner = [], [], []
    for shift in np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1])).reshape(3, -1).T * box:
        near = np.linalg.norm(x + shift - x[i], axis=1) <= blockers
        centres.append(x[near] + shift), rad.append(radii[near]), owner.append(np.nonzero(near)[0])
    centres, rad, owner = np.concatenate(centres), np.concatenate(rad), np.concatenate(owner)
    distance = np.linalg.norm(centres - x[i], axis=1)
    hits = ray_trace(centres, rad, int(np.argmin(distance)), n_rays)
    within = distance <= cutoff
    return np.bincount(owner[within], weights=hits[within], minlength=len(radii))
