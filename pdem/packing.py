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
def push_apart(x, radius, nbr_start, nbr_j, box, periodic_y, height, walls, relax, fixed):
    """One Gauss-Seidel sweep removing a fraction `relax` of every overlap, each move
    seen by the pairs after it (twice as fast to converge as Jacobi; big spheres move
    less). fixed[i]: particle i does not move (the frozen context of an interface),
    or an empty array: all move. Returns the largest overlap relative to the smaller
    diameter met in the sweep."""
    n = x.shape[0]
    any_fixed = fixed.shape[0] == n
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
            if any_fixed:
                if fixed[i] and fixed[j]:
                    continue
                wi = 0.0 if fixed[i] else (1.0 if fixed[j] else wi)
            s = relax * overlap / r
            for c, d in ((0, dx), (1, dy), (2, dz)):
                x[i, c] += s * wi * d
                x[j, c] -= s * (1.0 - wi) * d
    for i in range(n):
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




NOT_FIXED = np.zeros(0, dtype=np.bool_)
RELAX = 1.0                 # of each overlap per Gauss-Seidel visit
STAGE_TOLERANCE = 0.1       # overlaps left at the inflation stages (only the last one is held to the tolerance)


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

    def rebuild(scale):
        order = nlist.sort_order(state[0], n)
        state[0], state[1] = state[0][order], state[1][order]
        nlist.build(state[0], state[1] * scale, n, box, 0.0)

    def sweep(scale, count, tol, relax=RELAX):
        worst = np.inf
        for k in range(count):
            if k % 10 == 0:
                rebuild(scale)
            worst = push_apart(state[0], state[1] * scale, nlist.start, nlist.partners,
                               box, not walls, box[1], walls, relax, NOT_FIXED)
            if worst < tol:
                # confirm on a fresh list without moving: the running measure misses
                # overlaps made after a pair's visit and pairs that came within reach
                rebuild(scale)
                worst = push_apart(state[0], state[1] * scale, nlist.start, nlist.partners,
                                   box, not walls, box[1], walls, 0.0, NOT_FIXED)
                if worst < tol:
                    break
        return worst

    scales = np.linspace(start_scale, 1.0, stages) if start_scale < 1.0 else np.array([1.0])
    for scale in scales[:-1]:
        sweep(scale, 500, max(tolerance, STAGE_TOLERANCE))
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


# ----- start states built block by block (each rank only the blocks of its slab)
BLOCK_THICKNESS = 10.0   # generation blocks along z, at least this many largest diameters thick
INTERFACE_REACH = 3.0    # particles within this (largest diameters) of a block face move to heal it
# (a thick layer heals in fewer sweeps; reach + reach + context <= BLOCK_THICKNESS keeps the faces
# of a block independent of each other, so each is healed from its two blocks alone)
INTERFACE_CONTEXT = 1.5  # and those up to this much further hold still around them


def block_faces(length_z, d_max):
    """z faces of the generation blocks: a function of the box and the sizes only, so
    the start state does not depend on how many ranks build it."""
    count = max(1, int(length_z // (BLOCK_THICKNESS * d_max)))
    return np.linspace(0.0, length_z, count + 1)


def block_ranges(diameters, faces):
    """Contiguous ranges of the drawn sizes per block, so each block holds the solid
    volume of its share of the box (the volume fraction is the same in every block)."""
    solid = np.cumsum(np.asarray(diameters, dtype=np.float64) ** 3)
    cuts = np.searchsorted(solid, faces[1:-1] / faces[-1] * solid[-1])
    return np.concatenate(([0], cuts, [len(diameters)])).astype(np.int64)


def _heal_interface(lower, upper, face, box, walls, d_max, tolerance):
    """Remove the overlaps across one block face: `lower` and `upper` are (x, radius) of
    the blocks below and above it (each packed periodic in z on its own, so they do not
    fit each other). Particles within INTERFACE_REACH of the face move, those within
    the context beyond hold still, by the same sweeps as the packing; x are changed in
    place. Depends on these two blocks only: the same on every rank that builds them."""
    reach, depth = INTERFACE_REACH * d_max, (INTERFACE_REACH + INTERFACE_CONTEXT) * d_max
    below = np.nonzero(lower[0][:, 2] > face - depth)[0]
    above = np.nonzero(upper[0][:, 2] < face + depth)[0]
    x = np.concatenate([lower[0][below], upper[0][above]])
    radius = np.concatenate([lower[1][below], upper[1][above]])
    fixed = np.abs(x[:, 2] - face) > reach
    origin = face - depth - d_max
    x[:, 2] -= origin
    local = np.array([box[0], box[1], 4.0 * (depth + d_max)])      # no wrap in z: the pairs span < half of it
    nlist = NeighbourList(Frame(np.zeros(3), local, [1, 0 if walls else 1, 0]), 1.05 * d_max, 0.1 * d_max)
    n = len(radius)
    index = np.arange(n)

    def rebuild(scaled):
        nonlocal x, radius, fixed, index
        order = nlist.sort_order(x, n)             # the cell order the list wants
        x, radius, fixed, index = x[order], radius[order], fixed[order], index[order]
        nlist.build(x, scaled(), n, local, 0.0)

    def heal(scale, count, tol):
        scaled = lambda: np.where(fixed, radius, radius * scale)      # noqa: E731
        worst = np.inf
        for k in range(count):
            if k % 10 == 0:
                rebuild(scaled)
            worst = push_apart(x, scaled(), nlist.start, nlist.partners, local, not walls, box[1], walls, RELAX, fixed)
            if worst < tol:          # confirmed on a fresh list, as in random_packing
                rebuild(scaled)
                worst = push_apart(x, scaled(), nlist.start, nlist.partners, local, not walls, box[1], walls, 0.0,
                                   fixed)
                if worst < tol:
                    break
        return worst

    worst = heal(1.0, 4000, tolerance)
    if worst >= tolerance:
        raise SceneError("particles.volume_fraction", None,
                         f"the packing blocks could not be joined at z = {face:.4g} (overlaps {worst:.2g} d); "
                         "lower the volume fraction or raise particles.overlap_tolerance")
    x[:, 2] += origin
    back = np.empty_like(x)
    back[index] = x
    lower[0][below] = back[:len(below)]
    upper[0][above] = back[len(below):]


def blocked_packing(diameters, box_lengths, walls, tolerance, seed, z_range=None):
    """A random packing built in blocks along z (block_faces): block b packs its own
    contiguous range of the sizes (block_ranges) from its own stream of the seed,
    periodic in z over its thickness, and every face between two blocks is healed
    (_heal_interface). z_range = (lo, hi): only the blocks that can hold particles
    ending in lo <= z < hi are built, and only those particles are returned, so a rank
    holds O(N/K + two blocks); None: the whole box. Returns x, radius, ids; the same
    particles, ids and positions whatever z_range cuts them into."""
    box = np.asarray(box_lengths, dtype=np.float64)
    diameters = np.asarray(diameters, dtype=np.float64)
    d_max = float(diameters.max())
    faces = block_faces(box[2], d_max)
    count = len(faces) - 1
    ranges = block_ranges(diameters, faces)
    lo, hi = (0.0, box[2]) if z_range is None else z_range
    margin = INTERFACE_REACH * d_max + d_max          # how far a healed particle can end up outside its block

    def wanted(b):
        a, c = faces[b] - margin, faces[b + 1] + margin
        return any(a < hi + shift and c > lo + shift for shift in (-box[2], 0.0, box[2]))

    blocks = {}
    for b in range(count):
        if not wanted(b):
            continue
        rng = np.random.default_rng([seed, 1, b])
        x, radius = random_packing(diameters[ranges[b]:ranges[b + 1]], [box[0], box[1], faces[b + 1] - faces[b]],
                                   walls, tolerance, rng)
        x[:, 2] += faces[b]
        blocks[b] = (x, radius, ranges[b] + np.arange(len(radius), dtype=np.int64))
    if count > 1:
        for b in sorted(blocks):
            above = (b + 1) % count
            if above not in blocks or (count == 2 and b == 1 and 0 not in blocks):
                continue
            upper = blocks[above]
            if above == 0:                                # the periodic face z = Lz: block 0 seen one box up
                upper = (upper[0].copy(), upper[1])
                upper[0][:, 2] += box[2]
            _heal_interface(blocks[b], upper, faces[b + 1], box, walls, d_max, tolerance)
            if above == 0:
                upper[0][:, 2] -= box[2]
                blocks[0][0][:] = upper[0]
    if not blocks:
        return np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64)
    x = np.concatenate([blocks[b][0] for b in sorted(blocks)])
    radius = np.concatenate([blocks[b][1] for b in sorted(blocks)])
    ids = np.concatenate([blocks[b][2] for b in sorted(blocks)])
    x[:, 2] -= np.floor(x[:, 2] / box[2]) * box[2]
    keep = (x[:, 2] >= lo) & (x[:, 2] < hi)
    return x[keep], radius[keep], ids[keep]
