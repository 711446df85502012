"""Monte-Carlo ray tracing of view factors between spheres: the reference the radiation
tests compare with, independent of the marking algorithm. Rays leave uniformly
distributed surface points of sphere i in cosine-weighted directions; the first
sphere each ray hits receives it."""
import numpy as np
def ray_trace(centers, radii, i, n_rays, seed=1, floor=None):
    """Fraction of cosine-distributed rays from sphere i whose first hit is each sphere;
    floor: a plane y = floor takes part too, and (fractions, the plane's) is returned."""
    rng = np.random.default_rng(seed)
    c = np.asarray(centers, float); r = np.asarray(radii, float)
    hits = np.zeros(len(r))
    plane = 0
    chunk = 200000
    for start in range(0, n_rays, chunk):
        m = min(chunk, n_rays - start)
        normal = rng.normal(size=(m, 3)); normal /= np.linalg.norm(normal, axis=1)[:, None]
        origin = c[i] + r[i] * normal
        # cosine-weighted direction about the normal
        u1, u2 = rng.random(m), rng.random(m)
        rr, th = np.sqrt(u1), 2 * np.pi * u2
        t1 = np.cross(normal, np.where(np.abs(normal[:, :1]) < 0.9, [[1, 0, 0]], [[0, 1, 0]]))
        t1 /= np.linalg.norm(t1, axis=1)[:, None]
        t2 = np.cross(normal, t1)
        d = (rr * np.cos(th))[:, None] * t1 + (rr * np.sin(th))[:, None] * t2 + np.sqrt(1 - u1)[:, None] * normal
        best = np.full(m, np.inf); who = np.full(m, -1)
        if floor is not None:            # the plane first: a sphere nearer along the ray takes the ray from it
            down = d[:, 1] < 0.0
            best[down] = (floor - origin[down, 1]) / d[down, 1]
            who[down] = len(r)
        for j in range(len(r)):
            if j == i: continue
            oc = origin - c[j]
            b = np.einsum("ij,ij->i", oc, d); cc = np.einsum("ij,ij->i", oc, oc) - r[j] ** 2
            disc = b * b - cc
            t = -b - np.sqrt(np.maximum(disc, 0))
            ok = (disc > 0) & (t > 1e-12) & (t < best)
            best[ok] = t[ok]; who[ok] = j
        hits += np.bincount(who[who >= 0], minlength=len(r) + 1)[:len(r)]
        plane += np.count_nonzero(who == len(r))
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
