"""View factors (5.10-5.26) against Monte-Carlo ray tracing (tests/raytrace.py)."""
import math

import numpy as np
import pytest

from radiation import equal_area_points, view_factors
from raytrace import ray_trace, ray_trace_in_periodic_bed
from conftest import scene_from
from pdem.box import Box
from pdem.simulation import initial_state

RAYS = 2_000_000


def _rotated(centres, seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return np.asarray(centres, float) @ q.T


def test_equal_area_points():
    for n in (100, 400, 1600, 10000):
        p = equal_area_points(n)
        assert abs(len(p) / n - 1) < 0.03
        assert np.allclose(np.linalg.norm(p, axis=1), 1.0)
        assert np.abs(p.mean(axis=0)).max() < 3.0 / np.sqrt(n)      # no side favoured


@pytest.mark.parametrize("gap", [0.0, 0.5, 1.0, 2.0, 4.0])
def test_two_spheres_match_ray_tracing_in_any_orientation(gap):
    centres = [[0.0, 0.0, 0.0], [1.0 + 0.5 * gap, 0.0, 0.0]]        # S = gap (r = 0.5)
    reference = ray_trace(centres, [0.5, 0.5], 0, RAYS)[1]
    sigma = np.sqrt(reference / RAYS)                                 # Monte-Carlo error
    for points, tolerance in ((400, 0.07), (10000, 0.02)):
        values = [view_factors(_rotated(centres, seed), [0.5, 0.5], surface_points=points, cutoff=10.0,
                               shadowing="points")[0, 1]
                  for seed in range(4)]
        assert np.ptp(values) < 1e-12                                  # no dependence on orientation
        assert abs(values[0] - reference) < tolerance * reference + 3 * sigma


def test_reciprocity_of_unequal_spheres_far_apart():
    """A_i F_ij = A_j F_ji holds for the cap model once the gap exceeds the larger
    radius; near contact it does not, so the exchange uses a symmetric pair factor."""
    r = [0.5, 0.25]
    for distance in (2.0, 3.0):
        F = view_factors([[0, 0, 0], [distance, 0, 0]], r, cutoff=10.0).toarray()
        assert abs(r[0] ** 2 * F[0, 1] / (r[1] ** 2 * F[1, 0]) - 1) < 0.03


def test_shadowing_against_ray_tracing():
    """Three spheres and the surface points (shadowing = points): in line the far one is
    hidden (ray tracing agrees: 0); offset, the model's blind angle (5.3.3: caps are
    judged from the centre of i) loses part of the partly hidden sphere: at most 0.003
    of i's radiation here (the beams, tests/test_beams.py, see past the blocker)."""
    in_line = [[0, 0, 0], [1.5, 0, 0], [3.0, 0, 0]]
    assert ray_trace(in_line, [0.5] * 3, 0, RAYS)[2] == 0.0
    assert view_factors(in_line, [0.5] * 3, cutoff=5.0, shadowing="points")[0, 2] == 0.0
    for offset in (0.6, 1.2):
        centres = [[0, 0, 0], [1.5, 0, 0], [3.0, offset, 0]]
        reference = ray_trace(centres, [0.5] * 3, 0, RAYS)
        F = view_factors(centres, [0.5] * 3, surface_points=10000, cutoff=5.0, shadowing="points").toarray()[0]
        assert abs(F[1] - reference[1]) < 0.02 * reference[1]
        assert -0.003 < F[2] - reference[2] < 0.001
        assert F[2] <= reference[2] + 0.001                            # the blind angle only hides


@pytest.mark.parametrize("phi,expected", [(0.58, 0.99), (0.40, 0.90)])
def test_dense_bed_view_factors_sum_to_what_the_cutoff_sees(phi, expected):
    """Within a 3 d cutoff an interior particle of a phi >= 0.55 bed sees (almost) all
    its radiation land on neighbours; a looser bed loses a tenth beyond the cutoff.
    Ray tracing of the same bed agrees."""
    scene = scene_from({"particles": {"volume_fraction": phi, "diameter": 1.0, "density": 1.0, "seed": 2},
                        "box": {"boundary": "periodic", "size_in_diameters": [7, 7, 7]},
                        "contact": {"stiffness": 1e4}})
    state = initial_state(scene, Box(scene.derived.box, "periodic"))
    F = view_factors(state.x, state.radius, box=scene.derived.box)
    sums = np.asarray(F.sum(axis=1)).ravel()
    assert abs(sums.mean() - expected) < 0.02
    assert sums.max() <= 1.0 + 1e-12                        # by construction (the emission budget)
    # the central particle against ray tracing among the periodic images around it:
    # rays are counted for the spheres within the cutoff (3 d) and blocked by all
    # within 4 d, so what passes beyond the cutoff is what the model lets escape
    L = np.array(scene.derived.box)
    i = int(np.argmin(np.linalg.norm(state.x - L / 2, axis=1)))
    reference = ray_trace_in_periodic_bed(state.x, state.radius, L, i, 400_000)
    model = F[i].toarray().ravel()
    assert abs(model.sum() - reference.sum()) < 0.02        # measured 0.011 (0.58) and 0.015 (0.40)
    if phi >= 0.55:     # the bed's property, from the rays (0.989); the model's row of one particle
        assert abs(reference.sum() - 1.0) < 0.02            # spreads more (0.978 here; 5 % of rows below 0.971)
    # per neighbour the cap model and its blind angle (5.3.3) err, in units of the view
    # factor of two touching spheres (0.0762, as Fig. 5.16 normalises), by 1.2 % (0.58)
    # and 1.5 % (0.40) on average and 7.5 % at most (the dissertation against fvDOM:
    # 1.5 % and 8.5 %); Monte-Carlo noise here is 0.2 %
    error = np.abs(model - reference)[(model > 0) | (reference > 0)] / 0.0762
    assert error.mean() < 0.025
    assert error.max() < 0.12
    assert np.abs(model - reference).sum() < 0.15


@pytest.mark.parametrize("shadowing", ["points", "beams"])
@pytest.mark.parametrize("solid_angle", ["exact", "fit"])
def test_no_particle_emits_more_than_it_has_in_polydisperse_beds_and_between_walls(solid_angle, shadowing):
    """Row sums of F (particles and the two planes) never exceed 1, whatever the sizes:
    each neighbour gets at most what the nearer ones left. Without that budget a
    dense polydisperse bed reached 1.03 (the ratio of a cap's free points to its
    points overshoots where few points fall inside)."""
    from radiation.view_factors import row_view_factors, point_layout
    from radiation.beams import beam_pattern, beam_view_factors
    from radiation.exact import table
    scene = scene_from({"particles": {"volume_fraction": 0.6, "density": 1.0, "seed": 3, "size_distribution": "uniform",
                                      "min_diameter": 0.5, "max_diameter": 2.0},
                        "box": {"boundary": "walls", "size_in_diameters": [6, 6, 6]},
                        "shear": {"wall_velocity": 1.0}, "contact": {"stiffness": 1e4}})
    state = initial_state(scene, Box(scene.derived.box, "walls"))
    x, r = np.ascontiguousarray(state.x), np.ascontiguousarray(state.radius)
    n, L = len(r), np.array(scene.derived.box)
    cutoff = 3.0 * 2.0 * r.max()
    x, r, start, rows, cols, codes, transposed = _rows_of_pairs(x, r, cutoff)
    F = np.zeros((len(cols), 2))
    F_ij, F_ji = F[:, 0], F[:, 1]
    pairs = (n, start, rows, cols, codes, *transposed, np.ones(n), F, np.zeros((27, 3)))
    if shadowing == "points":
        points = equal_area_points(400)
        F_wall = row_view_factors(x, r, *pairs, points, *point_layout(points), cutoff, np.ones(2, dtype=np.int64), L[1],
                                  solid_angle == "exact", table())
    else:
        F_wall = beam_view_factors(x, r, np.arange(len(r)), *pairs, beam_pattern(64), 64, cutoff, np.ones(2, dtype=np.int64), L[1],
                                   solid_angle == "exact", table())
    sums = np.bincount(rows, F_ij, n) + np.bincount(cols, F_ji, n) + F_wall.sum(axis=1)
    assert F_ij.min() >= 0.0 and F_ji.min() >= 0.0 and F_wall.min() >= 0.0
    assert sums.max() <= 1.0 + 1e-12
    assert np.median(sums) > 0.95                   # and the budget is not what sets them: most are below it
    # the spheres on the bottom plane against rays: the planes come after the particles
    # (each lies in front of them); taken at their surface gap, a sphere on the plane got
    # the whole half of its emission, 0.5, where its neighbours on the plane hide 20-45 %
    # of it (model - rays: mean 0.138, largest 0.224 that way; now 0.04-0.05 and 0.14-0.16,
    # the cap about the line of centres misplacing a big sphere's small neighbours'
    # share of its downward emission)
    near_wall = np.nonzero(x[:n, 1] < r + 0.1)[0]
    error = F_wall[near_wall, 0] - _wall_view_by_rays(x[:n], r, L, cutoff, tuple(near_wall))
    assert len(near_wall) >= 20
    assert np.abs(error).mean() < 0.07 and np.abs(error).max() < 0.2


def _rows_of_pairs(x, r, cutoff):
    """What row_view_factors takes of a bed without periodic images: the particles in cell
    order, the half list's rows within the cutoff and their transpose."""
    from radiation.view_factors import half_pair_rows, transpose_pairs
    from pdem.neighbours import Frame, NeighbourList
    n = len(r)
    frame = Frame(x.min(axis=0) - cutoff, x.max(axis=0) - x.min(axis=0) + 2 * cutoff, np.zeros(3, dtype=np.int64))
    nlist = NeighbourList(frame, 2.0 * r.max(), cutoff - 2.0 * r.min())
    order = nlist.sort_order(x, n)
    x, r = np.ascontiguousarray(x[order]), np.ascontiguousarray(r[order])
    nlist.build(x, r, n, np.ones(3), 0.0)
    start, cols, codes = nlist.start, nlist.partners[:nlist.n_pairs], nlist.images[:nlist.n_pairs]
    rows = half_pair_rows(start)
    return x, r, start, rows, cols, codes, transpose_pairs(n, start, rows, cols, codes)


def test_a_lines_cube_cell_holds_it_whatever_its_length():
    """cube_cell (the cap masks' cell of a direction), given lines of any length (the
    walk no longer makes them unit vectors), against the cell's own centre as cap_masks
    places it: within half a cell's diagonal of the direction (atan(sqrt(2) / CUBE) at a
    face's centre, smaller towards its edges), and the same cell at any length. Random
    directions, and the ties of the cube's edges and corners (which axis is largest,
    decided by arithmetic on 0/1 weights)."""
    from numba import njit
    from radiation.view_factors import CUBE, cube_cell

    @njit
    def cells(u, scale):
        return np.array([cube_cell(scale * u[k, 0], scale * u[k, 1], scale * u[k, 2]) for k in range(u.shape[0])])

    rng = np.random.default_rng(8)
    u = rng.normal(size=(20000, 3))
    ties = np.array([[1, 1, 1], [1, 1, 0], [0, 1, 1], [1, 0, 1], [-1, 1, -1], [0, 0, 1], [0, -1, 0], [1, -1, 0]], float)
    u = np.concatenate([u, ties, rng.choice([-1.0, 1.0], size=(200, 3)) * ties[rng.integers(0, len(ties), 200)]])
    u /= np.linalg.norm(u, axis=1)[:, None]
    cell = cells(u, 1.0)
    for scale in (1e-3, 0.37, 6.0, 1e4):
        assert np.array_equal(cells(u, scale), cell)
    face, ia, ib = cell // (CUBE * CUBE), cell // CUBE % CUBE, cell % CUBE
    a, b = (ia + 0.5) / CUBE * 2.0 - 1.0, (ib + 0.5) / CUBE * 2.0 - 1.0
    sign = np.where(face % 2 == 0, 1.0, -1.0)
    centre = np.where((face // 2 == 0)[:, None], np.stack([sign, a, b], axis=1),
                      np.where((face // 2 == 1)[:, None], np.stack([a, sign, b], axis=1), np.stack([a, b, sign], axis=1)))
    centre /= np.linalg.norm(centre, axis=1)[:, None]
    angle = np.arccos(np.clip(np.sum(centre * u, axis=1), -1.0, 1.0))
    assert angle.max() <= math.atan(math.sqrt(2.0) / CUBE) + 1e-12
    assert len(np.unique(cell)) > 0.9 * 6 * CUBE * CUBE          # and the cells are all in use


def test_claim_bits_takes_a_lines_free_bits_and_counts_them():
    """pdem.jit.claim_bits (the cap masks' test as vector operations) against numpy."""
    from numba import njit
    from pdem.jit import LINE_WORDS, claim_bits

    @njit
    def claim(lines, row, free_bits):
        return claim_bits(lines, row, free_bits)

    rng = np.random.default_rng(5)
    lines = rng.integers(0, 2 ** 63, size=(9, LINE_WORDS), dtype=np.uint64) * np.uint64(2) + np.uint64(1)
    free = rng.integers(0, 2 ** 63, size=LINE_WORDS + 3, dtype=np.uint64)
    for row in (0, 4, 8):
        before = free.copy()
        hit = lines[row] & before[:LINE_WORDS]
        count = claim(lines, row, free)
        assert count == sum(bin(int(word)).count("1") for word in hit)
        assert np.array_equal(free[:LINE_WORDS], before[:LINE_WORDS] ^ hit)
        assert np.array_equal(free[LINE_WORDS:], before[LINE_WORDS:])       # nothing past the line


@pytest.mark.parametrize("surface_points,mean,largest", [(60, 0.035, 0.6), (400, 0.022, 0.2), (600, 0.02, 0.17)])
def test_cap_masks_shadow_as_the_points_themselves(surface_points, mean, largest):
    """The cap masks (one 64-byte line per cap up to N_p = 448, taken by claim_bits; more
    words beyond) against testing each cap's points one by one (visible_share), on the same
    points in a dense bed: they differ only where the masks' binning (a cap's direction
    within half a cell, its half-angle within half a level, ~1 deg) moves a point across a
    cap's edge: measured mean 2.3, 1.5, 1.3 %, largest 45, 14, 11 % of the touching pair's
    factor at N_p = 60, 400, 600 (limits 1.5x those). A lost free-bit update or count
    would shadow nothing or too much."""
    from radiation.view_factors import LINE_WORDS, point_layout, row_view_factors
    from radiation.exact import exact_view_factor, table
    scene = scene_from({"particles": {"volume_fraction": 0.55, "diameter": 1.0, "density": 1.0, "seed": 4},
                        "box": {"boundary": "periodic", "size_in_diameters": [9, 9, 9]},
                        "contact": {"stiffness": 1e4}})
    state = initial_state(scene, Box(scene.derived.box, "periodic"))
    x, r = np.ascontiguousarray(state.x), np.ascontiguousarray(state.radius)     # its images left out
    n, cutoff = len(r), 3.0
    x, r, start, rows, cols, codes, transposed = _rows_of_pairs(x, r, cutoff)
    points = equal_area_points(surface_points)
    ring_start, ring_theta, masks = point_layout(points)
    assert (masks.shape[1] == LINE_WORDS) == (surface_points <= 448)
    factors = []
    for table_of_caps in (masks, np.zeros((0, LINE_WORDS), dtype=np.uint64)):
        F = np.zeros((len(cols), 2))
        row_view_factors(x, r, n, start, rows, cols, codes, *transposed, np.ones(n), F, np.zeros((27, 3)),
                         points, ring_start, ring_theta, table_of_caps, cutoff, np.zeros(2, dtype=np.int64), 0.0,
                         True, table())
        factors.append(F.ravel())
    masked, scanned = factors
    touching = exact_view_factor(1.0, 0.5, 0.5)
    seen = (masked > 0) | (scanned > 0)
    assert seen.sum() > 10 * n                      # every row sees its near neighbours
    difference = np.abs(masked - scanned)[seen] / touching
    assert difference.mean() < mean and difference.max() < largest


@pytest.mark.parametrize("r,cutoff", [(0.5, 3.0), (0.5e-3, 5e-3), (2.0, 12.0)])
def test_equal_spheres_levels_by_distance_bins_are_the_levels_of_their_pair_factors(r, cutoff):
    """equal_level (row_view_factors' level of an equal sphere's cap, from distance bins)
    against mask_level of the pair factor itself, at 200,000 distances and on both sides
    of every level's edge: the same level everywhere (a bin that holds an edge computes it)."""
    from numba import njit
    from radiation.exact import EQUAL_COLUMN, table, tabulated_view_factor_equal
    from radiation.view_factors import equal_level, equal_level_table, mask_level

    @njit
    def both(distances, r, cutoff, column):
        levels, per_bin = equal_level_table(r, cutoff, column)
        binned, direct = np.empty(len(distances), np.int64), np.empty(len(distances), np.int64)
        for k in range(len(distances)):
            binned[k] = equal_level(distances[k], r, column, levels, per_bin)
            direct[k] = mask_level(1.0 - 2.0 * tabulated_view_factor_equal(distances[k], r, column))
        return binned, direct

    column = np.ascontiguousarray(table()[:, EQUAL_COLUMN])
    distances = np.concatenate([np.linspace(0.5 * r, cutoff, 200_000),
                                np.random.default_rng(1).uniform(1.5 * r, cutoff, 200_000)])
    binned, direct = both(distances, r, cutoff, column)
    edges = np.nonzero(np.diff(direct[:200_000]))[0]
    assert len(edges) >= 10                          # the levels change along the way
    near = np.concatenate([np.nextafter(distances[edges], -np.inf), distances[edges], distances[edges + 1],
                           np.nextafter(distances[edges + 1], np.inf)])
    binned_near, direct_near = both(near, r, cutoff, column)
    assert np.array_equal(binned, direct) and np.array_equal(binned_near, direct_near)


def test_order_by_gap_is_a_stable_argsort():
    """The rows' counting sort (buckets even in the cube of the distance) and its insertion
    sort against numpy's stable argsort: overlaps, ties, one neighbour, all at one gap,
    gaps spread as in a bed and as a few far outliers."""
    from numba import njit
    from radiation.view_factors import order_by_gap

    @njit
    def order_of(gaps, contact):
        order = np.zeros(len(gaps), dtype=np.uint64)
        order_by_gap(gaps, len(gaps), contact, order, np.zeros(len(gaps) + 1, dtype=np.int64),
                     np.zeros(len(gaps), dtype=np.int64))
        return order

    rng = np.random.default_rng(2)
    beds = [np.cbrt(rng.uniform(1.0, 27.0, 120)) - 1.0, np.round(rng.uniform(-0.2, 2.0, 200), 2),
            np.array([0.3]), np.full(17, 0.5), np.concatenate([rng.uniform(-0.9, 0.1, 50), [40.0, 90.0]]),
            rng.uniform(-1e-3, 1e-3, 64)]
    for gaps in beds:
        for contact in (1.0, 0.01, 30.0):
            assert np.array_equal(order_of(gaps, contact), np.argsort(gaps, kind="stable"))


_WALL_RAYS = {}


def _wall_view_by_rays(x, r, L, cutoff, rows, rays=20_000):
    """The view factor to the plane y = 0 of each of `rows` by ray tracing among the
    spheres (periodic images in x and z) within the cutoff and a diameter; once per bed."""
    key = (x.tobytes(), rows)
    if key not in _WALL_RAYS:
        images = [np.array([a * L[0], 0.0, b * L[2]]) for a in (-1, 0, 1) for b in (-1, 0, 1)]
        centres, radii = np.concatenate([x + s for s in images]), np.tile(r, len(images))
        views = []
        for i in rows:
            close = np.linalg.norm(centres - x[i], axis=1) <= cutoff + 2.0 * r.max()
            c, cr = centres[close], radii[close]
            views.append(ray_trace(c, cr, int(np.argmin(np.linalg.norm(c - x[i], axis=1))), rays, floor=0.0)[1])
        _WALL_RAYS[key] = np.array(views)
    return _WALL_RAYS[key]


SIGMA = 5.670374419e-8
R = 0.5e-3


def _hot_pair(distance, emissivity, cutoff=5.0):
    from conftest import simulation
    tables = {"particles": {"count": 2, "diameter": 2 * R, "density": 1000.0, "arrangement": "lattice"},
              "box": {"boundary": "periodic", "size": [0.02, 0.02, 0.02]},
              "contact": {"stiffness": 1e-9}, "integration": {"time_step": 1e-3},
              "thermal": {"model": "lumped", "conductivity": 1.0, "heat_capacity": 1000.0,
                          "heat_transfer_coefficient": 0.0, "fluid_temperature": 300.0,
                          "initial_temperature": 300.0, "coupling_interval": 1},
              "radiation": {"model": "view_factor", "cutoff": cutoff, "emissivity": emissivity}}
    sim = simulation(tables, x=[[0.01, 0.01, 0.01], [0.01 + distance, 0.01, 0.01]], v=[[0, 0, 0]] * 2,
                     radius=[R, R])
    o = np.argsort(sim.state.ids)
    sim.thermal.T[o[0], :] = 1000.0
    sim.thermal.T_surface[o[0]] = 1000.0
    return sim, o


@pytest.mark.parametrize("emissivity", [1.0, 0.6])
def test_pair_exchange_is_5_27(emissivity):
    """Q = sigma (T1^4 - T2^4) / ((1-e)/(A e) + (1-e)/(A e) + 1/(F A)): the radiosity
    of a pair network gives exactly the two-surface formula (5.27)."""
    sim, o = _hot_pair(1.5e-3, emissivity)
    sim.thermal.step(sim)
    q = sim.thermal.radiation.q_rad[o]
    F = view_factors([[0, 0, 0], [1.5e-3, 0, 0]], [R, R])[0, 1]
    A = 4 * np.pi * R ** 2
    e = emissivity
    expected = SIGMA * (1000.0 ** 4 - 300.0 ** 4) / (2 * (1 - e) / (A * e) + 1 / (F * A))
    assert q[1] == pytest.approx(expected, rel=1e-9)
    assert q[0] == -q[1]                                    # pairwise: what one loses the other gains


def test_radiation_conserves_energy_in_a_hot_bed_and_contacts_respect_the_coupling_limit():
    from conftest import simulation
    tables = {"particles": {"volume_fraction": 0.55, "diameter": 1e-3, "density": 2500.0, "seed": 4},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [8, 10, 8]},
              "shear": {"rate": 10.0, "gdot_star": 0.05},
              "thermal": {"model": "radial", "shells": 5, "peclet": 1.0, "conductivity": 1.0, "biot": 0.0,
                          "top_temperature": 1000.0, "bottom_temperature": 300.0, "initial_temperature": 600.0,
                          "fixed_region_thickness": 1.5e-3},
              "radiation": {"model": "view_factor", "emissivity": 0.8}}
    sim = simulation(tables)
    assert sim.scene.derived.halo_width >= 3e-3
    for _ in range(6):
        sim.run(200)
    rad = sim.thermal.radiation
    assert abs(rad.q_rad.sum()) <= 1e-12 * np.abs(rad.q_rad).sum()         # zero to round-off
    row = sim.sample()
    assert abs(row["thermal_energy_residual"]) <= 1e-9 * row["thermal_energy"]
    assert row["q_rad"][1] < 0                                              # heat flows down, from hot to cold
    T = sim.thermal.T[:sim.state.n_owned]
    assert T.min() >= 300.0 - 1e-9 and T.max() <= 1000.0 + 1e-9
    # radiation is implicit, but contact conduction is explicit: a thermal step far beyond
    # its limit is refused, not integrated wildly
    from pdem.errors import RunError
    sim.thermal.dt *= 1e4
    with pytest.raises(RunError, match="coupling limit"):
        sim.thermal.step(sim)


def _hot_bed(model, emissivity, top, bottom, conductivity, shells=10, **radiation):
    from conftest import simulation
    tables = {"particles": {"volume_fraction": 0.55, "diameter": 1e-3, "density": 2500.0, "seed": 4},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [8, 10, 8]},
              "shear": {"rate": 10.0, "gdot_star": 0.05},
              "thermal": {"model": model, "peclet": 1.0, "conductivity": conductivity, "biot": 0.0,
                          "top_temperature": top, "bottom_temperature": bottom,
                          "initial_temperature": bottom, "fixed_region_thickness": 1.5e-3},
              "radiation": {"model": "view_factor", "emissivity": emissivity, **radiation}}
    if model == "radial":
        tables["thermal"]["shells"] = shells
    return simulation(tables)


@pytest.mark.parametrize("model", ["lumped", "radial"])
@pytest.mark.parametrize("emissivity", [0.1, 1.0])
def test_extreme_radiation_stays_bounded_at_any_step(model, emissivity):
    """T from 1 K to 2,000 K, Pi2 = 1e6 (a conductivity of a few micro-W/(m K)) and
    thermal steps a thousand times beyond the explicit radiative limit: the exchange is
    implicit with frozen chord slopes, so no temperature leaves [1 K, 2,000 K], none
    is NaN, the radiative rates sum to zero and the energy budget closes."""
    probe = _hot_bed(model, emissivity, 2000.0, 1.0, 1.0)
    conductivity = probe.scene.derived.pi2 / 1e6          # Pi2 is inversely proportional to it
    sim = _hot_bed(model, emissivity, 2000.0, 1.0, conductivity)
    assert sim.scene.derived.pi2 == pytest.approx(1e6, rel=1e-9)
    rng = np.random.default_rng(3)
    n = sim.state.n_owned
    sim.thermal.T[:] = rng.uniform(1.0, 2000.0, size=(n, 1))      # every particle somewhere in the range
    sim.thermal.T_surface[:n] = sim.thermal.T[:, -1]
    sim.thermal.dt = 0.2 * sim.scene.derived.thermal.coupling_limit     # contacts stay explicit
    explicit_limit = sim.scene.derived.thermal.radiation_limit
    assert sim.thermal.dt > 1e3 * explicit_limit
    for _ in range(5):
        sim.thermal.step(sim)
        T = sim.thermal.T
        assert np.all(np.isfinite(T))
        assert T.min() >= 1.0 - 1e-9 and T.max() <= 2000.0 * (1 + 1e-12)
    rad = sim.thermal.radiation
    assert abs(rad.q_rad.sum()) <= 1e-12 * np.abs(rad.q_rad).sum()
    row = sim.sample()
    assert abs(row["thermal_energy_residual"]) <= 1e-9 * row["thermal_energy"]
    # the bed heats towards region A's temperature without overshooting it
    assert 1.0 < row["mean_temperature"] < 2000.0


@pytest.mark.parametrize("emissivity, solve, remedy", [
    (0.5, "the grey radiosity", "raise radiation.radiosity_tolerance"),
    (1.0, "the implicit radiative step", "lower thermal.coupling_interval")])     # black: no radiosity solve
def test_a_radiation_solve_that_does_not_converge_says_what_helps(monkeypatch, emissivity, solve, remedy):
    """The implicit step's tolerance is fixed (radiation.model.IMPLICIT_TOLERANCE: its
    bound on the temperatures needs a converged solve), so its failure points to
    shorter thermal steps, not to the radiosity's tolerance."""
    import radiation.model as model
    from pdem.errors import RunError
    solve_pair_system = model.solve_pair_system
    monkeypatch.setattr(model, "solve_pair_system", lambda *a, **k: solve_pair_system(*a, **{**k, "max_iterations": 0}))
    sim = _hot_bed("lumped", emissivity, 1000.0, 300.0, 1.0)
    n = sim.state.n_owned
    sim.thermal.T[:] = np.random.default_rng(5).uniform(300.0, 1000.0, size=(n, 1))   # from one temperature
    sim.thermal.T_surface[:n] = sim.thermal.T[:, -1]                                  # both start converged
    with pytest.raises(RunError, match=f"{solve} did not converge to .* in 0 iterations; {remedy}"):
        sim.thermal.step(sim)


def test_metre_sized_hot_particles_with_thin_shells_stay_bounded():
    """4 sigma T^3 A far above what a surface shell of R/10 conducts: explicit, the
    capacity-free surface node would overshoot; implicit it stays within [T_bot, T_top]."""
    from conftest import simulation
    tables = {"particles": {"volume_fraction": 0.55, "diameter": 1.0, "density": 2.0, "seed": 4},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [8, 10, 8]},
              "shear": {"rate": 1.0, "gdot_star": 0.05},
              "thermal": {"model": "radial", "shells": 10, "peclet": 1.0, "conductivity": 1.0, "biot": 0.0,
                          "top_temperature": 1000.0, "bottom_temperature": 300.0, "fixed_region_thickness": 1.5},
              "radiation": {"model": "view_factor"}}
    sim = simulation(tables)
    for _ in range(5):
        sim.thermal.step(sim)
        assert np.all(sim.thermal.T <= 1000.0 + 1e-9) and np.all(sim.thermal.T >= 300.0 - 1e-9)
    surface_conductance = 4 * np.pi * 0.5 ** 2 * 2 * 1.0 * 10 / 0.5
    g = sim.thermal.radiation.linearised[2]
    assert g.max() > 0.1 * surface_conductance            # the regime the explicit scheme could not take
    assert abs(sim.sample()["thermal_energy_residual"]) <= 1e-9 * sim.sample()["thermal_energy"]


@pytest.mark.parametrize("i_break", [1e-2, 1e-4, 1e-8])
def test_iterative_reflection_approaches_the_exact_radiosity(i_break):
    """The dissertation's successive reflections (5.28-5.32) stop once a bounce moves
    every heat rate by less than i_break of the largest direct one; the error left
    against the exact radiosity is of that order (the bounces shrink by at most 1 - eps)."""
    rates = {}
    for reflection in ("exact", "iterative"):
        sim = _hot_bed("lumped", 0.5, 1000.0, 300.0, 1.0, reflection=reflection, reflection_tolerance=i_break)
        n = sim.state.n_owned
        sim.thermal.T[:] = np.random.default_rng(3).uniform(300.0, 1000.0, size=(n, 1))
        sim.thermal.T_surface[:n] = sim.thermal.T[:, 0]
        sim.thermal.step(sim)
        rates[reflection] = sim.thermal.radiation.q_rad.copy()
        if reflection == "iterative":
            bounces = sim.thermal.radiation.iterations
    scale = np.abs(rates["exact"]).max()
    error = np.abs(rates["iterative"] - rates["exact"]).max() / scale
    assert error < 2.0 * i_break / 0.5               # geometric tail after the last bounce: i_break/eps
    assert abs(rates["iterative"].sum()) <= 1e-12 * np.abs(rates["iterative"]).sum()
    assert 1 <= bounces < 200


def test_the_radiosity_solve_starts_from_the_last_one_and_gives_the_same_radiosity():
    """The exact grey radiosity of a thermal step starts its conjugate gradients from
    the last step's (carried per particle through rebuilds and checkpoints, a declared
    field): fewer iterations than from the emission, the same radiosity to the solve's
    tolerance (1e-10 of the residual: 1e-8 of J is far above what it leaves)."""
    sim = _hot_bed("lumped", 0.5, 1000.0, 300.0, 1.0)
    radiation, n = sim.thermal.radiation, sim.state.n_owned
    sim.thermal.T[:, 0] = sim.thermal.T_surface[:n] = np.linspace(300.0, 1000.0, n)
    sim.thermal.step(sim)
    for _ in range(3):
        surface = sim.thermal.T_surface.copy()
        sim.thermal.step(sim)
    warm, warm_iterations = radiation.radiosity.copy(), radiation.iterations
    assert "radiosity" in radiation.declare(sim).fields
    radiation.radiosity = None                       # the same system from the emission
    area = 4.0 * np.pi * sim.state.radius ** 2
    cold = radiation._radiosity(sim.domain, SIGMA * surface ** 4, area, n)[:n]
    assert warm_iterations < radiation.iterations         # 10 against 13 (measured)
    assert np.abs(warm - cold).max() <= 1e-8 * np.abs(cold).max()


def test_pair_exchange_by_iteration_is_5_27():
    sim, o = _hot_pair(1.5e-3, 0.6)
    sim.thermal.radiation.reflection, sim.thermal.radiation.i_break = "iterative", 1e-10
    sim.thermal.step(sim)
    q = sim.thermal.radiation.q_rad[o]
    F = view_factors([[0, 0, 0], [1.5e-3, 0, 0]], [R, R])[0, 1]
    A, e = 4 * np.pi * R ** 2, 0.6
    assert q[1] == pytest.approx(SIGMA * (1000.0 ** 4 - 300.0 ** 4) / (2 * (1 - e) / (A * e) + 1 / (F * A)), rel=1e-8)


def test_reflection_that_cannot_converge_stops_with_a_message(monkeypatch):
    """Limited to 3 bounces, eps = 0.1 cannot reach i_break = 1e-12: a clear stop. A
    bed at one temperature exchanges nothing and stops at once (judged against
    round-off, not against a zero first rate)."""
    import radiation.model
    from pdem.errors import RunError
    monkeypatch.setattr(radiation.model, "MAX_BOUNCES", 3)
    sim = _hot_bed("lumped", 0.1, 1000.0, 300.0, 1.0, reflection="iterative", reflection_tolerance=1e-12)
    n = sim.state.n_owned
    sim.thermal.T[:, 0] = sim.thermal.T_surface[:n] = np.linspace(300.0, 1000.0, n)
    with pytest.raises(RunError, match="radiation.reflection_tolerance"):
        sim.thermal.step(sim)
    uniform = _hot_bed("lumped", 0.1, 300.0, 300.0 - 1e-9, 1.0, reflection="iterative", reflection_tolerance=1e-12)
    uniform.thermal.step(uniform)
    assert uniform.thermal.radiation.iterations == 1


def test_escaping_share_and_switching_periodic_exchange_off():
    """radiation_escaping is the area-weighted share of emission no neighbour within
    the cutoff receives: 1 - the mean view-factor row sum of the bed (symmetrised).
    Without periodic exchange (5.5) no pair crosses a box face, more escapes, and the
    exchange still conserves energy."""
    from conftest import simulation
    tables = {"particles": {"volume_fraction": 0.58, "diameter": 1e-3, "density": 2500.0, "seed": 2},
              "box": {"boundary": "periodic", "size_in_diameters": [7, 7, 7]},
              "shear": {"initial_profile": False}, "contact": {"stiffness": 1000.0},
              "thermal": {"model": "lumped", "conductivity": 1.0, "heat_capacity": 800.0, "biot": 0.0,
                          "initial_temperature": 500.0, "coupling_interval": 1},
              "radiation": {"model": "view_factor"}}
    escaping = {}
    for periodic in (True, False):
        tables["radiation"]["periodic_exchange"] = periodic
        sim = simulation(tables)
        n = sim.state.n_owned
        sim.thermal.T[:, 0] = np.linspace(400.0, 900.0, n)
        sim.thermal.T_surface[:n] = sim.thermal.T[:, 0]
        sim.thermal.step(sim)
        rad = sim.thermal.radiation
        escaping[periodic] = sim.sample()["radiation_escaping"]
        assert abs(rad.q_rad.sum()) <= 1e-12 * np.abs(rad.q_rad).sum()
        codes = rad.pairs[3]
        if periodic:
            assert np.any(codes != 13)
            F = view_factors(sim.state.x[:n], sim.state.radius[:n], box=sim.box.lengths).tocsr()
            A = 4 * np.pi * sim.state.radius[:n] ** 2
            symmetric = 0.5 * (A[:, None] * F.toarray() + (A[:, None] * F.toarray()).T)
            assert escaping[True] == pytest.approx(1 - symmetric.sum() / A.sum(), abs=1e-9)
        else:
            assert np.all(codes == 13)
    assert 0.0 < escaping[True] < 0.03
    assert escaping[False] > escaping[True] + 0.1          # most of a 7 d box lies within 3 d of a face


def test_pair_factors_outlive_a_rebuild_by_particle_ids():
    """Between view-factor updates a neighbour rebuild (new order, wrapped positions)
    keeps every pair's factor: looked up by id pair, it equals a fresh computation
    for particles that have not moved."""
    sim = _hot_bed("lumped", 1.0, 1000.0, 300.0, 1.0, view_factor_interval=100)
    rad = sim.thermal.radiation
    sim.thermal.step(sim)

    def by_ids():
        start, pj, af, _ = rad.pairs
        keys = rad._keys(sim.state.ids, start, pj)
        return dict(zip(keys.tolist(), af.tolist()))

    fresh = by_ids()
    sim.state.permute(np.random.default_rng(1).permutation(sim.state.n_owned))
    sim.rebuild()
    sim.thermal.step(sim)                     # a rebuild between updates: carried
    assert rad.stored is not None and by_ids() == fresh
    rad._pair_factors(sim)                    # and fresh again in the new layout
    again = by_ids()
    assert again.keys() == fresh.keys()
    assert max(abs(again[k] - v) for k, v in fresh.items()) <= 1e-15 * max(fresh.values())


def test_two_black_plates_of_particles_exchange_sigma_af_delta_t4():
    """Two square monolayers (periodic in x and z, so plates without edges) at 1000 K
    and 300 K, 1.5 d apart: the heat one plate receives is sigma (T1^4 - T2^4) times
    the sum over cross-plate pairs of the symmetric pair factor from
    radiation.view_factors, and it stays below the parallel-plate bound sigma (T1^4 -
    T2^4) per plate area."""
    from conftest import simulation
    d, side = 2 * R, 6
    grid = (np.arange(side) + 0.5) * d
    layer = np.array([[gx, 0.0, gz] for gx in grid for gz in grid])
    hot, cold = layer + [0, 3 * d, 0], layer + [0, 4.5 * d, 0]
    x = np.vstack([hot, cold])
    n = len(x)
    tables = {"particles": {"count": n, "diameter": d, "density": 1000.0, "arrangement": "lattice"},
              "box": {"boundary": "periodic", "size": [side * d, 12 * d, side * d]},
              "shear": {"initial_profile": False}, "contact": {"stiffness": 1e-9},
              "integration": {"time_step": 1e-3},
              "thermal": {"model": "lumped", "conductivity": 1.0, "heat_capacity": 1000.0,
                          "heat_transfer_coefficient": 0.0, "fluid_temperature": 300.0,
                          "initial_temperature": 300.0, "coupling_interval": 1},
              "radiation": {"model": "view_factor"}}
    sim = simulation(tables, x=x, v=np.zeros((n, 3)), radius=np.full(n, R))
    by_id = np.argsort(sim.state.ids)
    hot_rows = by_id[:len(hot)]
    sim.thermal.T[hot_rows, :] = 1000.0
    sim.thermal.T_surface[hot_rows] = 1000.0
    sim.thermal.step(sim)
    q = sim.thermal.radiation.q_rad[by_id]
    F = view_factors(x, np.full(n, R), box=[side * d, 12 * d, side * d]).toarray()
    A = 4 * np.pi * R ** 2
    af = 0.5 * A * (F[:len(hot), len(hot):] + F[len(hot):, :len(hot)].T)
    delta = SIGMA * (1000.0 ** 4 - 300.0 ** 4)
    assert q[len(hot):].sum() == pytest.approx(delta * af.sum(), rel=1e-10)
    assert q.sum() == pytest.approx(0.0, abs=1e-12 * np.abs(q).sum())
    # measured 0.78 of the parallel-plate exchange: the rest escapes sideways between the spheres
    assert 0.6 * delta * (side * d) ** 2 < q[len(hot):].sum() < delta * (side * d) ** 2


def test_flux_series_measures_the_radiative_conductivity_of_a_bed():
    """A static black bed with T linear in y (10 K over the box): the q_rad series
    (5.47, the region-B volume average of Q_ij r_ij) equals -k dT/dy with k = 4 sigma
    T^3 sum_pairs AF dy^2 / V from radiation.view_factors over the whole bed. Measured
    within 0.2 % for three packings; the linearisation of T^4 errs by (dT/T)^2 ~ 3e-4,
    the rest is the sampling of region B (10 of 16 diameters)."""
    from conftest import simulation
    d, height = 1e-3, 16e-3
    tables = {"particles": {"volume_fraction": 0.6, "diameter": d, "density": 2500.0, "seed": 3},
              "box": {"boundary": "periodic", "size_in_diameters": [10, 16, 10]},
              "shear": {"initial_profile": False}, "contact": {"stiffness": 1000.0},
              "thermal": {"model": "lumped", "conductivity": 1.0, "heat_capacity": 800.0, "biot": 0.0,
                          "top_temperature": 605.0, "bottom_temperature": 595.0, "initial_temperature": 600.0,
                          "fixed_region_thickness": 3 * d, "coupling_interval": 1},      # A and C as deep as the cutoff
              "radiation": {"model": "view_factor"}}
    sim = simulation(tables)
    n = sim.state.n_owned
    gradient = 10.0 / height
    sim.thermal.T[:, 0] = 600.0 + gradient * (np.mod(sim.state.x[:n, 1], height) - height / 2)
    sim.thermal.T_surface[:n] = sim.thermal.T[:, 0]
    sim.thermal.step(sim)
    q = sim.sample()["q_rad"]
    L = sim.box.lengths
    F = view_factors(sim.state.x[:n], sim.state.radius[:n], box=L).tocoo()
    dy = sim.state.x[F.col, 1] - sim.state.x[F.row, 1]
    dy -= L[1] * np.rint(dy / L[1])
    area = 4 * np.pi * sim.state.radius[F.row] ** 2
    k = 4 * SIGMA * 600.0 ** 3 * 0.5 * np.sum(area * F.data * dy ** 2) / np.prod(L)
    assert q[1] == pytest.approx(-k * gradient, rel=0.01)
    assert abs(q[0]) < 0.05 * abs(q[1]) and abs(q[2]) < 0.05 * abs(q[1])


def test_hot_walls_radiate_to_the_particles_they_see():
    """Between walls at 1000 K (bottom) and 300 K (top), a particle 2 d above the hot
    wall receives sigma A/2 (T_w^4 - T^4) (a sphere sees half of a plane), one hidden
    behind it receives less, one beyond the cutoff nothing; the energy the walls give
    is booked as boundary energy, so the budget closes."""
    from conftest import simulation
    tables = {"particles": {"count": 3, "diameter": 2 * R, "density": 1000.0, "arrangement": "lattice"},
              "box": {"boundary": "walls", "size": [0.02, 0.02, 0.02]},
              "shear": {"initial_profile": False}, "contact": {"stiffness": 1e-9}, "integration": {"time_step": 1e-3},
              "thermal": {"model": "lumped", "conductivity": 1.0, "heat_capacity": 1000.0,
                          "heat_transfer_coefficient": 0.0, "fluid_temperature": 300.0, "initial_temperature": 300.0,
                          "top_temperature": 300.0, "bottom_temperature": 1000.0, "coupling_interval": 1},
              "radiation": {"model": "view_factor"}}
    x = [[0.01, 0.002, 0.01], [0.0105, 0.0029, 0.01], [0.01, 0.01, 0.01]]
    sim = simulation(tables, x=x, v=[[0, 0, 0]] * 3, radius=[R] * 3)
    by_id = np.argsort(sim.state.ids)
    sim.thermal.step(sim)
    rad = sim.thermal.radiation
    F_wall = rad.wall_af[by_id, 0] / (4 * np.pi * R ** 2)
    assert F_wall[0] == 0.5 and 0.0 < F_wall[1] < 0.45 and F_wall[2] == 0.0
    q = rad.q_rad[by_id]
    assert q[0] == pytest.approx(SIGMA * 4 * np.pi * R ** 2 * 0.5 * (1000.0 ** 4 - 300.0 ** 4), rel=1e-12)
    for _ in range(20):
        sim.thermal.step(sim)
    row = sim.sample()
    assert row["thermal_energy_boundary"] > 0.0
    assert abs(row["thermal_energy_residual"]) <= 1e-12 * row["thermal_energy"]
    tables["radiation"]["wall_exchange"] = False               # and the switch turns it off
    off = simulation(tables, x=x, v=[[0, 0, 0]] * 3, radius=[R] * 3)
    off.thermal.step(off)
    assert np.all(off.thermal.radiation.q_rad == 0.0)


def test_the_flux_series_is_the_same_whenever_it_is_read():
    """The radiative flux (5.47) is made only when a sample or a checkpoint reads it
    (radiation.model.DeferredFlux): read every step or every fifth, the q_rad series of
    the same sheared run agrees to the bit where both have it, with the explicit rates
    updated every second thermal step (so a read sees an update made steps before, at
    positions that have moved since)."""
    from conftest import simulation
    tables = {"particles": {"volume_fraction": 0.5, "diameter": 1e-3, "density": 2500.0, "seed": 4},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [8, 8, 8]},
              "shear": {"rate": 10.0, "gdot_star": 0.05}, "contact": {"friction": 0.5},
              "thermal": {"model": "lumped", "conductivity": 1.0, "peclet": 1.0, "biot": 1.0, "top_temperature": 1200.0,
                          "bottom_temperature": 1000.0, "fixed_region_thickness": 2e-3, "coupling_interval": 2},
              "radiation": {"model": "view_factor", "emissivity": 0.8, "update_interval": 2}}
    series = []
    for every in (1, 5):
        sim = simulation(tables)
        rows = {}
        for step in range(1, 31):
            sim.run(1)
            if step % every == 0:
                rows[step] = sim.sample()["q_rad"]
        series.append(rows)
    common = sorted(set(series[0]) & set(series[1]))
    assert len(common) == 6 and any(np.any(series[0][s] != 0.0) for s in common)
    for step in common:
        assert np.array_equal(series[0][step], series[1][step]), step
