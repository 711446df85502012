"""Random packings built in z blocks (pdem.packing.blocked_packing), as every rank
builds its own slab: the same state whatever the slabs, overlaps within the
tolerance, and the structure of a random packing (radial distribution, no
crystalline order, no Bragg peak, no density defect at the joined block faces)."""
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.special import sph_harm_y

from pdem.packing import (BLOCK_THICKNESS, INTERFACE_REACH, _heal_interface, block_faces, blocked_packing,
                          random_packing)

PHI = 0.58
SIDE, HEIGHT = 16.0, 36.0                               # two blocks along z
N = int(round(PHI * SIDE * SIDE * HEIGHT / (math.pi / 6.0)))
BOX = [SIDE, SIDE, HEIGHT]
TOLERANCE = 1e-3


@pytest.fixture(scope="module")
def packing():
    return blocked_packing(np.ones(N), BOX, False, TOLERANCE, 11)


def _pairs(x, box, reach):
    tree = cKDTree(x % box, boxsize=box)
    pairs = tree.query_pairs(reach, output_type="ndarray")
    d = x[pairs[:, 0]] - x[pairs[:, 1]]
    d -= np.rint(d / box) * box
    return pairs, d


def test_the_same_particles_for_any_slabs(packing):
    x, r, ids = packing
    assert len(block_faces(HEIGHT, 1.0)) - 1 == int(HEIGHT // BLOCK_THICKNESS) >= 2
    assert np.array_equal(np.sort(ids), np.arange(N))
    for ranks in (2, 3, 5):
        bounds = np.linspace(0.0, HEIGHT, ranks + 1)
        parts = [blocked_packing(np.ones(N), BOX, False, TOLERANCE, 11, (bounds[k], bounds[k + 1]))
                 for k in range(ranks)]
        for k, part in enumerate(parts):          # each slab holds what it owns, nothing else
            assert np.all((part[0][:, 2] >= bounds[k]) & (part[0][:, 2] < bounds[k + 1]))
        got_ids = np.concatenate([p[2] for p in parts])
        got_x = np.concatenate([p[0] for p in parts])
        assert len(got_ids) == N
        a, b = np.argsort(ids), np.argsort(got_ids)
        assert np.array_equal(ids[a], got_ids[b])
        assert np.array_equal(x[a], got_x[b])             # bit for bit


def test_no_overlap_beyond_the_tolerance(packing):
    x, r, _ = packing
    box = np.array(BOX)
    pairs, d = _pairs(x, box, 1.0)
    overlap = 1.0 - np.linalg.norm(d, axis=1)
    assert overlap.max() < TOLERANCE
    assert np.sum(4.0 / 3.0 * np.pi * r ** 3) / np.prod(BOX) == pytest.approx(PHI, rel=1e-3)


def test_radial_distribution_and_no_crystalline_order(packing):
    """g(r): a contact peak at d, nothing inside, the split second peak of a random
    close packing at ~ sqrt(3) d and 2 d, and g -> 1 by 3 d. Steinhardt's global
    Q6 (measured 0.011; 0.0074 since the start is inserted without overlaps) over the bonds (< 1.2 d) stays at the level of a random packing (~ 1/sqrt(bonds)),
    far from FCC (0.575) or even 5 % of crystallites."""
    x, _, _ = packing
    box = np.array(BOX)
    pairs, d = _pairs(x, box, 3.5)
    dist = np.linalg.norm(d, axis=1)
    edges = np.linspace(0.0, 3.5, 71)
    counts, _ = np.histogram(dist, bins=edges)
    shell = 4.0 / 3.0 * np.pi * (edges[1:] ** 3 - edges[:-1] ** 3)
    g = counts / (0.5 * N * (N / np.prod(BOX)) * shell)
    centre = 0.5 * (edges[1:] + edges[:-1])
    assert dist.min() > 1.0 - TOLERANCE                              # nothing inside contact
    assert g[(centre > 1.0) & (centre < 1.05)].max() > 3.0        # the contact peak
    assert np.all(np.abs(g[centre > 2.75] - 1.0) < 0.1)            # no long-range order
    bonds = d[dist < 1.2]
    theta = np.arccos(np.clip(bonds[:, 2] / np.linalg.norm(bonds, axis=1), -1, 1))
    phi = np.arctan2(bonds[:, 1], bonds[:, 0])
    q6 = np.array([np.mean(sph_harm_y(6, m, theta, phi)) for m in range(-6, 7)])
    Q6 = math.sqrt(4.0 * math.pi / 13.0 * np.sum(np.abs(q6) ** 2))
    assert Q6 < 0.03, Q6


def test_no_bragg_peak(packing):
    """No long-range order (a grid the insertion left, say): the structure factor
    S(q) = |sum exp(i q.x)|^2 / N over the wavevectors of the box with 2 < |q| d < 8
    (the first peak of a dense liquid at ~7, a cubic grid of the volume per particle at
    6.5, FCC's (111) at 7.7) against its mean over those of the same length. Random: the
    ratio is exponential, its largest of ~39,000 about ln(39,000) ~ 11 (measured 13.0; 13.3 since the start is inserted without
    overlaps).
    Inserting one particle per cell of such a grid left a peak of 80 times the shell's
    mean at the grid's vectors (the pushes centre the particles in their cells), which
    the radial distribution and Q6 of the test before let pass. The wavevectors
    along z alone are left out: the harmonics of the block thickness see the seams
    (12-19 times the small mean there, S < 2.5), which the next test bounds."""
    x, _, _ = packing
    box = np.array(BOX)
    top = np.ceil(8.0 * box / (2.0 * np.pi)).astype(int)
    m = np.stack(np.meshgrid(*[np.arange(-k, k + 1) for k in top], indexing="ij"), -1).reshape(-1, 3)
    m = m[(m[:, 2] > 0) | ((m[:, 2] == 0) & ((m[:, 1] > 0) | ((m[:, 1] == 0) & (m[:, 0] > 0))))]  # S(-q) = S(q)
    m = m[(m[:, 0] != 0) | (m[:, 1] != 0)]
    q = m * (2.0 * np.pi / box)
    length = np.linalg.norm(q, axis=1)
    inside = (length > 2.0) & (length < 8.0)
    m, q, length = m[inside], q[inside], length[inside]
    # exp(i q.x) = e_x^mx e_y^my e_z^mz: the sums over the particles for every (mx, my, mz >= 0)
    # of the grid as one matrix product per mx (18x faster than an exponential per particle
    # and wavevector; the same S to 1e-12)
    waves = [np.exp(1j * np.outer(x[:, a], 2.0 * np.pi / box[a] * np.arange(-top[a], top[a] + 1)))
             for a in range(3)]
    sums = np.stack([(waves[0][:, k, None] * waves[1]).T @ waves[2][:, top[2]:] for k in range(2 * top[0] + 1)])
    s = np.abs(sums[m[:, 0] + top[0], m[:, 1] + top[1], m[:, 2]]) ** 2 / len(x)
    shell = np.digitize(length, np.linspace(2.0, 8.0, 61))
    mean = np.bincount(shell, weights=s) / np.maximum(np.bincount(shell), 1)
    ratio = s / mean[shell]
    assert len(q) > 10000
    assert ratio.max() < 25.0, (ratio.max(), q[np.argmax(ratio)])


def test_no_density_defect_at_the_joined_faces(packing):
    """Particles in 1 d thick layers centred on the block faces against the mean layer
    (~280 particles, counting noise 6 %). Healing pushes the two blocks apart a
    little: measured 0.89 and 0.93 at the two faces of this packing (0.90 and 0.97 since the
    start is inserted without overlaps and 3 d heal; 0.92 in the mean of
    12 faces of 40 x 40 d, 0.94 with 3 d; layers elsewhere 0.98-1.04), a seam the first shear strains erase; held here to at least 0.85 so
    it cannot grow."""
    x, _, _ = packing
    faces = block_faces(HEIGHT, 1.0)
    z = x[:, 2]
    layer = SIDE ** 2 * 1.0 * PHI / (math.pi / 6.0)                 # particles expected per layer
    for face in faces[:-1]:
        near = np.abs((z - face + HEIGHT / 2) % HEIGHT - HEIGHT / 2) < 0.5
        assert 0.85 < near.sum() / layer < 1.0 + 3.0 / math.sqrt(layer), face


@pytest.mark.parametrize("sizes", ["monodisperse", "uniform"])
def test_healing_moves_only_the_layer_at_the_face_and_keeps_it_there(sizes):
    """_heal_interface on two blocks packed on their own: particles beyond
    INTERFACE_REACH of the face do not move, the moved ones end within it (so they
    cannot land on particles the healing does not see: without that limit the
    over-relaxed sweeps pushed some through the held layer, 36 overlaps up to 0.66 d
    in a 1e6 packing), and no pair across the face overlaps beyond the tolerance."""
    rng = np.random.default_rng(3)
    thick = BLOCK_THICKNESS
    count = int(round(PHI * SIDE * SIDE * thick / (math.pi / 6.0)))
    d = np.ones(count) if sizes == "monodisperse" else rng.uniform(0.6, 1.0, count)
    d *= (PHI * SIDE * SIDE * thick / np.sum(math.pi / 6.0 * d ** 3)) ** (1.0 / 3.0)   # phi exactly
    d_max = float(d.max())
    lower = random_packing(d, [SIDE, SIDE, thick], False, TOLERANCE, np.random.default_rng(1))
    upper = random_packing(d, [SIDE, SIDE, thick], False, TOLERANCE, np.random.default_rng(2))
    upper[0][:, 2] += thick
    before = np.concatenate([lower[0], upper[0]])
    _heal_interface(lower, upper, thick, np.array([SIDE, SIDE, 2 * thick]), False, d_max, TOLERANCE)
    after = np.concatenate([lower[0], upper[0]])
    radius = np.concatenate([lower[1], upper[1]])
    moved = np.any(after != before, axis=1)
    assert moved.sum() > 0.3 * INTERFACE_REACH * 2 / (2 * thick) * len(radius)     # the layer did move
    assert np.all(np.abs(before[moved, 2] - thick) <= INTERFACE_REACH * d_max)
    assert np.all(np.abs(after[moved, 2] - thick) <= INTERFACE_REACH * d_max + 1e-12)
    box = np.array([SIDE, SIDE, 1e6])                      # z not periodic: only the healed face
    x = after % box
    pairs = cKDTree(x, boxsize=box).query_pairs(2 * d_max, output_type="ndarray")
    gap = x[pairs[:, 0]] - x[pairs[:, 1]]
    gap -= np.rint(gap / box) * box
    overlap = (radius[pairs[:, 0]] + radius[pairs[:, 1]] - np.linalg.norm(gap, axis=1)) / (
        2.0 * np.minimum(radius[pairs[:, 0]], radius[pairs[:, 1]]))
    assert overlap.max() < TOLERANCE


@pytest.mark.parametrize("walls", [False, True])
def test_a_lattice_is_built_per_slab_the_same_for_any_slabs(walls):
    """Lattice start states per slab (initial_state with the slab's z range): the same
    particles, ids, sizes and velocities for 1, 2, 3 and 5 slabs, each slab holding only
    its own, every site used at most once, and each z plane of sites holding its equal
    share of the particles (the sites left empty are drawn per plane)."""
    from conftest import scene_from
    from pdem.box import Box
    from pdem.simulation import initial_state
    boundary = "walls" if walls else "lees_edwards"
    scene = scene_from({"particles": {"count": 500, "density": 1.0, "seed": 5,
                                      "arrangement": "lattice", "velocity_fluctuation": 0.2,
                                      "size_distribution": "uniform", "min_diameter": 0.8, "max_diameter": 1.0},
                        "box": {"boundary": boundary, "size_in_diameters": [10, 10, 12]},
                        "shear": {"rate": 1.0} if not walls else {"wall_velocity": 1.0},
                        "contact": {"stiffness": 1e4}})
    box = Box(scene.derived.box, boundary, scene.derived.shear_rate, scene.derived.wall_velocity)
    whole = initial_state(scene, box)
    assert np.array_equal(np.sort(whole.ids), np.arange(500))
    assert len(np.unique(np.round(whole.x, 9), axis=0)) == 500            # one particle per site
    z_planes, per_plane = np.unique(np.round(whole.x[:, 2], 9), return_counts=True)
    assert per_plane.max() - per_plane.min() <= 1 and len(z_planes) > 5
    a = np.argsort(whole.ids)
    for ranks in (2, 3, 5):
        bounds = np.linspace(0.0, scene.derived.box[2], ranks + 1)
        parts = [initial_state(scene, box, (bounds[k], bounds[k + 1])) for k in range(ranks)]
        for k, part in enumerate(parts):
            assert np.all((part.x[:, 2] >= bounds[k]) & (part.x[:, 2] < bounds[k + 1]))
        ids = np.concatenate([p.ids for p in parts])
        b = np.argsort(ids)
        assert np.array_equal(whole.ids[a], ids[b])
        for field in ("x", "v", "radius"):
            got = np.concatenate([getattr(p, field) for p in parts])
            assert np.array_equal(getattr(whole, field)[a], got[b]), field


@pytest.mark.parametrize("walls", [False, True])
def test_the_extra_list_holds_every_near_pair_of_the_particles_that_moved_far(walls):
    """OverlapSweeps keeps its list valid by an extra list for the few particles that
    moved beyond half the skin: with 30 of them moved 0.3-0.6 d and the others up to
    0.2 d (below the limit, 0.25 d), the list and the extra list together hold every
    pair of a fast particle within the limit's gap (of two fast ones too: found in cells
    of their present positions), every overlapping pair, and no pair twice; against a
    tree search of all pairs."""
    from pdem.packing import PACKING_SKIN, OverlapSweeps
    rng = np.random.default_rng(3)
    box = np.array([10.0, 10.0, 10.0])
    n = int(PHI * box.prod() / (math.pi / 6.0))
    x0, radius = random_packing(np.ones(n), box, walls, TOLERANCE, rng)
    sweeps = OverlapSweeps(x0.copy(), radius.copy(), box, [True, not walls, True], walls, box[1])
    sweeps._ensure_list(1.0)
    limit = 0.5 * PACKING_SKIN * sweeps.d_max
    # the fast ones where a wall does not clip their move (it would leave them below the limit)
    room = (np.abs(sweeps.x[:, 1] - 0.5 * box[1]) < 0.5 * box[1] - sweeps.radius - 2.4 * limit if walls
            else np.ones(n, bool))
    step = rng.normal(size=(n, 3))
    step /= np.linalg.norm(step, axis=1)[:, None]
    length = rng.uniform(0.0, 0.8 * limit, n)
    # ten pairs beyond the skin (gap 0.6-0.75 d) move towards each other by 1.3 limits each,
    # to within the limit's gap: pairs of two fast ones the list lacks; ten more fast ones at random
    pairs, d = _pairs(sweeps.x, box, 1.75)
    gap = np.linalg.norm(d, axis=1) - 1.0
    closing, used = [], set()
    for (i, j), g, dij in zip(pairs.tolist(), gap, d):
        if 0.6 < g < 0.75 and room[i] and room[j] and not {i, j} & used and len(closing) < 10:
            closing.append((i, j))
            used |= {i, j}
            step[i], step[j] = -dij / np.linalg.norm(dij), dij / np.linalg.norm(dij)
            length[i] = length[j] = 1.3 * limit
    assert len(closing) == 10
    others = rng.choice(np.setdiff1d(np.nonzero(room)[0], list(used)), 10, replace=False)
    length[others] = rng.uniform(1.2 * limit, 2.4 * limit, 10)
    sweeps.x += step * length[:, None]
    if walls:                        # the sweeps keep centres a radius off the walls
        sweeps.x[:, 1] = np.clip(sweeps.x[:, 1], sweeps.radius, box[1] - sweeps.radius)
    builds = sweeps.rebuilds
    sweeps._ensure_list(1.0)
    assert sweeps.rebuilds == builds and sweeps.n_extra > 0      # the extra list, not a rebuild
    nl = sweeps.nlist
    listed = [tuple(sorted((i, int(j)))) for i in range(n) for j in nl.partners[nl.start[i]:nl.start[i + 1]]]
    row, partner, _ = sweeps.extra
    extra = [tuple(sorted((int(i), int(j)))) for i, j in zip(row[:sweeps.n_extra], partner[:sweeps.n_extra])]
    held = listed + extra
    assert len(set(held)) == len(held)                            # no pair twice
    x = sweeps.x.copy()
    tree_box = box.copy()
    if walls:
        tree_box[1] = 4.0 * box[1]                                # no wrap in y
        x[:, 1] += box[1]
    pairs, d = _pairs(x, tree_box, 1.0 + limit)
    gap = np.linalg.norm(d, axis=1) - 1.0
    is_fast = np.linalg.norm(sweeps.x - sweeps.x_built, axis=1) >= limit
    assert is_fast.sum() == 30
    needed = {tuple(p) for p, g in zip(pairs.tolist(), gap) if g < 0.0 or (g < limit and is_fast[p].any())}
    assert needed <= set(held)
    assert needed - set(listed)                                   # which the list alone lacked
    both_fast = {p for p in needed - set(listed) if is_fast[list(p)].all()}
    assert both_fast                                              # pairs of two fast ones among them


@pytest.mark.parametrize("sizes", ["monodisperse", "uniform"])
def test_no_overlap_with_the_walls_beyond_the_tolerance(sizes):
    """Between walls the planes are held to the tolerance like the pairs (relative to the
    diameter). The sweeps kept off the planes only the particles they moved, at the
    radii of the stage: 0.11-0.12 d inside a plane at full size before."""
    rng = np.random.default_rng(2)
    d = np.ones(N) if sizes == "monodisperse" else rng.uniform(0.5, 1.5, N)
    box = np.array([SIDE, SIDE, HEIGHT]) * (1.0 if sizes == "monodisperse" else np.cbrt(np.mean(d ** 3)))
    x, r, ids = blocked_packing(d, box, True, TOLERANCE, 4)
    assert np.array_equal(np.sort(ids), np.arange(N))
    assert len(block_faces(box[2], d.max())) - 1 >= (2 if sizes == "monodisperse" else 1)
    wall = np.maximum(r - x[:, 1], x[:, 1] + r - box[1]) / (2.0 * r)
    assert wall.max() <= TOLERANCE
    lifted = x.copy()
    lifted[:, 1] += box[1]                       # no wrap in y: a box three heights tall
    tree_box = box * [1.0, 3.0, 1.0]
    pairs, dvec = _pairs(lifted, tree_box, 2.0 * r.max())
    overlap = (r[pairs[:, 0]] + r[pairs[:, 1]] - np.linalg.norm(dvec, axis=1)) / (
        2.0 * np.minimum(r[pairs[:, 0]], r[pairs[:, 1]]))
    assert overlap.max() <= TOLERANCE


def test_the_same_particles_for_any_slabs_between_walls():
    """The planes' sweeps are per block too: between walls the slabs' particles are the
    whole packing's, bit for bit."""
    whole = blocked_packing(np.ones(N), BOX, True, TOLERANCE, 5)
    half = 0.5 * HEIGHT
    parts = [blocked_packing(np.ones(N), BOX, True, TOLERANCE, 5, z) for z in ((0.0, half), (half, HEIGHT))]
    got_ids = np.concatenate([p[2] for p in parts])
    got_x = np.concatenate([p[0] for p in parts])
    a, b = np.argsort(whole[2]), np.argsort(got_ids)
    assert np.array_equal(whole[2][a], got_ids[b]) and np.array_equal(whole[0][a], got_x[b])


@pytest.mark.parametrize("walls", [False, True])
@pytest.mark.parametrize("sizes", ["mono", "wide"])
def test_sequential_insertion_places_every_sphere_without_overlap(walls, sizes):
    """The packing's start (sequential_insertion): every sphere placed, none overlapping
    another across the periodic faces (a tree search of all pairs), centres in the box
    and a wall radius off the walls, the same from the same seed. Wide sizes (0.1-1)
    put dozens in a cell, so the cells' slots grow on the way; a dense insertion
    (phi 0.3 of the inserted spheres) runs out of candidates and draws more."""
    from pdem.packing import sequential_insertion
    rng = np.random.default_rng(8)
    box = np.array([9.0, 7.0, 11.0])
    n = 1500 if sizes == "mono" else 6000
    radius = np.full(n, 0.5) if sizes == "mono" else rng.uniform(0.05, 0.5, n)
    volume = np.sum(4.0 / 3.0 * math.pi * radius ** 3)
    inserted = radius * (0.3 * box.prod() / volume) ** (1.0 / 3.0)      # phi 0.3: several draws each
    wall_radius = 1.2 * inserted
    x = sequential_insertion(inserted, wall_radius, box, walls, np.random.default_rng(5))
    assert np.array_equal(x, sequential_insertion(inserted, wall_radius, box, walls, np.random.default_rng(5)))
    assert np.all((x >= 0.0) & (x < box))
    if walls:
        assert np.all(x[:, 1] >= wall_radius) and np.all(x[:, 1] <= box[1] - wall_radius)
    tree_box = box.copy()
    shifted = x.copy()
    if walls:                                  # no wrap in y
        tree_box[1] = 4.0 * box[1]
        shifted[:, 1] += box[1]
    pairs, d = _pairs(shifted, tree_box, 3.0 * inserted.max())
    gap = np.linalg.norm(d, axis=1) - inserted[pairs[:, 0]] - inserted[pairs[:, 1]]
    assert len(pairs) and gap.min() >= -1e-5 * inserted.max()      # single-precision cells


def test_sequential_insertion_declines_crowded_cells_and_the_packing_goes_on():
    """Sizes so wide that the cells of the largest sphere would hold crowds (one of 10 d
    among 20,000 of 0.1 d: 2,500 a cell), or spheres too many to place one by one (past
    the saturation of a random sequential insertion, phi ~ 0.38): the insertion
    declines, and random_packing starts from uniform draws instead."""
    from pdem.packing import sequential_insertion
    d = np.full(20001, 0.1)
    d[0] = 10.0
    box = np.array([40.0, 40.0, 40.0])
    assert sequential_insertion(0.4 * d, 0.5 * d, box, False, np.random.default_rng(1)) is None
    few = np.full(1000, 0.3)           # phi 0.065 of the inserted spheres: placed
    cube = np.array([12.0, 12.0, 12.0])
    assert sequential_insertion(few, few, cube, False, np.random.default_rng(1)) is not None
    many = np.full(4000, 0.5)          # phi 1.2
    assert sequential_insertion(many, many, cube, False, np.random.default_rng(1)) is None
