"""Start states made from a seed: sizes drawn from the scene's distribution, then a
random packing (insert at random, inflate in stages, push overlapping pairs apart)
or a simple-cubic lattice. Reproducible: the same seed gives the same state."""
import math

import numpy as np

from .errors import SceneError
from .jit import kernel
from .neighbours import Frame, NeighbourList


def draw_diameters(p, n, rng):
    kind = p.size_distribution
    if kind == "monodisperse":
        return np.full(n, p.diameter)
    if kind == "uniform":
        return rng.uniform(p.min_diameter, p.max_diameter, n)
    if kind == "lognormal":
        s = p.lognormal_sigma
        z = rng.standard_normal(n)
        while True:  # truncate at 3 sigma by redrawing
            bad = np.abs(z) > 3.0
            if not bad.any():
                break
            z[bad] = rng.standard_normal(int(bad.sum()))
        return p.diameter * np.exp(s * z)
    fractions = np.asarray(p.number_fractions, dtype=float)
    return rng.choice(np.asarray(p.diameters), size=n, p=fractions / fractions.sum())


@kernel
def push_apart(x, radius, nbr_start, nbr_j, box, periodic_y, height, walls, relax):
    """One Jacobi sweep removing a fraction `relax` of every overlap (big spheres move
    less). Returns the largest overlap relative to the smaller diameter before the sweep."""
    n = x.shape[0]
    move = np.zeros((n, 3))
    worst = 0.0
    for i in range(n):
        for k in range(nbr_start[i], nbr_start[i + 1]):
            j = nbr_j[k]
            dx = x[i, 0] - x[j, 0]
            dy = x[i, 1] - x[j, 1]
            dz = x[i, 2] - x[j, 2]
            if periodic_y:
                dy -= np.rint(dy / box[1]) * box[1]
            dx -= np.rint(dx / box[0]) * box[0]
            dz -= np.rint(dz / box[2]) * box[2]
            r = math.sqrt(dx * dx + dy * dy + dz * dz)
            overlap = radius[i] + radius[j] - r
            if overlap <= 0.0:
                continue
            rel = overlap / (2.0 * min(radius[i], radius[j]))
            if rel > worst:
                worst = rel
            if r == 0.0:
                dx, dy, dz, r = 1e-9, 0.0, 0.0, 1e-9
            vi = radius[i] ** 3
            vj = radius[j] ** 3
            wi = vj / (vi + vj)
            s = relax * overlap / r
            for c, d in ((0, dx), (1, dy), (2, dz)):
                move[i, c] += s * wi * d
                move[j, c] -= s * (1.0 - wi) * d
    for i in range(n):
        for c in range(3):
            x[i, c] += move[i, c]
        if walls:
            lo = radius[i]
            hi = height - radius[i]
            if x[i, 1] < lo:
                x[i, 1] = lo
            elif x[i, 1] > hi:
                x[i, 1] = hi
        for c in range(3):
            if c == 1 and walls:
                continue
            x[i, c] -= np.floor(x[i, c] / box[c]) * box[c]
            if x[i, c] >= box[c]:
                x[i, c] = 0.0
    return worst


def random_packing(diameters, box_lengths, walls, tolerance, rng, stages=40):
    """Positions for spheres of the given diameters with overlaps below `tolerance`.

    1. Insert at phi = 0.25 and inflate in stages, removing overlaps after each
       (fast up to phi ~ 0.6 for monodisperse spheres).
    2. Near random close packing that jams (phi_J ~ 0.634 for a quench), so then
       over-inflate by 5 % and shrink back slowly while pushing (the force-biased
       scheme of Moscinski and Bargiel), which reaches phi = 0.64.
    """
    box = np.asarray(box_lengths, dtype=np.float64)
    n = len(diameters)
    radius = 0.5 * np.asarray(diameters, dtype=np.float64)
    x = rng.uniform(0.0, 1.0, (n, 3)) * box
    if walls:
        x[:, 1] = radius + rng.uniform(0.0, 1.0, n) * (box[1] - 2 * radius)
    phi = np.sum(np.pi / 6 * diameters ** 3) / np.prod(box)
    start_scale = min(1.0, (0.25 / phi) ** (1.0 / 3.0))
    d_max = 2 * radius.max()
    nlist = NeighbourList(Frame(np.zeros(3), box, [1, 0 if walls else 1, 1]), 1.05 * d_max, 0.1 * d_max)
    state = [x, radius]

    def sweep(scale, count, tol, relax=0.6):
        worst = np.inf
        for k in range(count):
            if k % 10 == 0:
                order = nlist.sort_order(state[0], n)
                state[0], state[1] = state[0][order], state[1][order]
                nlist.build(state[0], state[1] * scale, n, box, 0.0)
            worst = push_apart(state[0], state[1] * scale, nlist.start, nlist.partners,
                               box, not walls, box[1], walls, relax)
            if worst < tol:
                break
        return worst

    scales = np.linspace(start_scale, 1.0, stages) if start_scale < 1.0 else np.array([1.0])
    for scale in scales[:-1]:
        sweep(scale, 500, max(tolerance, 1e-3))
    worst = sweep(1.0, 2000, tolerance)
    if worst >= tolerance:
        sweep(1.05, 2000, 1e-3)
        for scale in np.linspace(1.05, 1.0, 400):
            sweep(scale, 50, 0.0)
            worst = sweep(1.0, 1, tolerance, relax=0.0)   # measure only
            if worst < tolerance:
                break
    if worst >= tolerance:
        raise SceneError("particles.volume_fraction", round(float(phi), 4),
                         f"random packing reached overlaps of {worst:.2g} d, above particles.overlap_tolerance = {tolerance}; "
                         "lower the volume fraction or raise the tolerance")
    return state[0], state[1]


def lattice_positions(diameters, box_lengths, walls, rng):
    """Simple-cubic sites filling the box; n sites chosen at random when there are more."""
    box = np.asarray(box_lengths, dtype=np.float64)
    n = len(diameters)
    d_max = float(np.max(diameters))
    span = box.copy()
    if walls:
        span[1] -= d_max
    per_axis = np.maximum(1, np.floor(span / d_max).astype(int))
    if np.prod(per_axis) < n:
        raise SceneError("particles.arrangement", "lattice",
                         f"{np.prod(per_axis)} lattice sites of spacing d_max fit, {n} needed; use 'random'")
    # as many sites per axis as needed, spread evenly
    counts = per_axis.copy()
    while True:
        shrunk = False
        for a in np.argsort(-counts):
            trial = counts.copy()
            trial[a] -= 1
            if trial[a] >= 1 and np.prod(trial) >= n:
                counts = trial
                shrunk = True
                break
        if not shrunk:
            break
    axes = []
    for a in range(3):
        spacing = span[a] / counts[a]
        first = (0.5 * d_max if (walls and a == 1) else 0.0) + 0.5 * spacing
        axes.append(first + spacing * np.arange(counts[a]))
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    pick = np.sort(rng.choice(len(grid), size=n, replace=False))
    return grid[pick]
