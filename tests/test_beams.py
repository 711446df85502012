"""Shadowing by beams (radiation/beams.py) against Monte-Carlo ray tracing
(tests/raytrace.py): the parallax of the emitter that the surface points, judged from
the emitter's centre, miss."""
import math

import numpy as np
import pytest

from conftest import scene_from
from pdem.box import Box
from pdem.simulation import initial_state
from radiation import view_factors
from radiation.beams import BEAM_RAYS, beam_pattern
from radiation.exact import exact_view_factor
from raytrace import ray_trace, ray_trace_in_periodic_bed


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q


# Fig. 5.11: i at the origin, j on the axis at d_j, k at d_k and angle alpha (r = 0.5)
THREE = [(1.5, 2.5), (1.25, 3.0), (2.0, 3.5)]
ALPHAS = (25.0, 30.0, 35.0, 40.0)
RAYS_THREE = 3_000_000


def _three(d_j, d_k, alpha):
    a = math.radians(alpha)
    return np.array([[0.0, 0.0, 0.0], [d_j, 0.0, 0.0], [d_k * math.cos(a), d_k * math.sin(a), 0.0]])


@pytest.fixture(scope="module")
def three_sphere_references():
    return {(d_j, d_k, alpha): ray_trace(_three(d_j, d_k, alpha), [0.5] * 3, 0, RAYS_THREE)[2]
            for d_j, d_k in THREE for alpha in ALPHAS}


@pytest.mark.parametrize("rays", BEAM_RAYS)
def test_three_spheres_are_within_3_percent_of_the_unshadowed_factor_beyond_25_degrees(rays, three_sphere_references):
    """The partly hidden sphere's factor against ray tracing in two orientations of the
    group, in units of its unshadowed factor F_max: within 3 % (plus twice the traced
    noise, 0.3-0.5 %) for alpha >= 25 deg (measured at most 2.5 %, the same in any
    orientation), where the centre view errs by up to 22 % (a close blocker hides what
    i's side sees past it)."""
    worst_points = 0.0
    for (d_j, d_k, alpha), reference in three_sphere_references.items():
        f_max = exact_view_factor(d_k, 0.5, 0.5)
        for seed in (0, 1):
            centres = _three(d_j, d_k, alpha) @ _rotation(seed).T
            F = view_factors(centres, [0.5] * 3, cutoff=5.0, beam_rays=rays, shadowing="beams")[0, 2]
            noise = math.sqrt(reference / RAYS_THREE)
            assert abs(F - reference) < 0.03 * f_max + 2 * noise, (d_j, d_k, alpha, seed, (F - reference) / f_max)
        if rays == BEAM_RAYS[0]:
            points = view_factors(_three(d_j, d_k, alpha), [0.5] * 3, cutoff=5.0, shadowing="points")[0, 2]
            worst_points = max(worst_points, abs(points - reference) / f_max)
    if rays == BEAM_RAYS[0]:
        assert worst_points > 0.1          # the centre view's blind angle: what this test tells apart


@pytest.fixture(scope="module")
def dense_bed():
    scene = scene_from({"particles": {"volume_fraction": 0.58, "diameter": 1.0, "density": 1.0, "seed": 3},
                        "box": {"boundary": "periodic", "size_in_diameters": [7, 7, 7]},
                        "contact": {"stiffness": 1e4}})
    state = initial_state(scene, Box(scene.derived.box, "periodic"))
    L = np.array(scene.derived.box)
    rows = []
    for centre in (0.5 * L, np.array([0.2, 0.7, 0.4]) * L):
        i = int(np.argmin(np.linalg.norm(state.x - centre, axis=1)))
        rows.append((i, ray_trace_in_periodic_bed(state.x, state.radius, L, i, 1_000_000)))
    return state.x, state.radius, L, rows


@pytest.mark.parametrize("shadowing,mean_limit,max_limit", [("beams", 0.01, 0.05), ("points", 0.025, 0.12)])
def test_dense_bed_rows_against_ray_tracing(dense_bed, shadowing, mean_limit, max_limit):
    """Two interior particles of a phi 0.58 bed, every neighbour within the 3 d cutoff:
    the error per neighbour in units of the touching pair's factor (traced noise
    0.3 %). Beams: at most 1 % on average and 5 % at most (measured 0.25-0.35 % and
    1.6-3 % in other beds); the centre view of the points errs several times as much
    (measured 1.2-1.4 % and 6.6-9.3 %), its bounds are the dissertation's against fvDOM."""
    x, r, L, rows = dense_bed
    F = view_factors(x, r, box=L, shadowing=shadowing)
    touching = exact_view_factor(1.0, 0.5, 0.5)
    errors = []
    for i, reference in rows:
        model = F[i].toarray().ravel()
        seen = (model > 0) | (reference > 0)
        error = np.abs(model - reference)[seen] / touching
        errors.append((error.mean(), error.max()))
        assert error.mean() < mean_limit and error.max() < max_limit, (shadowing, i, error.mean(), error.max())
        assert model.sum() <= 1.0 + 1e-12
    if shadowing == "beams":
        points = view_factors(x, r, box=L, shadowing="points")
        worse = [np.abs(points[i].toarray().ravel() - reference)[(points[i].toarray().ravel() > 0) | (reference > 0)]
                 .max() / touching for i, reference in rows]
        assert max(worse) > max(e[1] for e in errors)      # the parallax is what the beams add


@pytest.mark.parametrize("ratio", [0.1, 0.5, 2.0, 10.0])
def test_unshadowed_pairs_keep_the_exact_factor_and_reciprocity(ratio):
    """Two spheres of any radius ratio: no blocker, so the factor is the exact
    two-sphere value (the table) in any orientation, and A_i F_ij = A_j F_ji."""
    r = np.array([0.5, 0.5 * ratio])
    for gap in (0.0, 0.3, 2.0):
        distance = r.sum() + gap * r.min()
        for seed in range(3):
            centres = np.array([[0.0, 0.0, 0.0], [distance, 0.0, 0.0]]) @ _rotation(seed).T
            F = view_factors(centres, r, cutoff=50.0, shadowing="beams").toarray()
            assert abs(F[0, 1] / exact_view_factor(distance, r[0], r[1]) - 1) < 1e-6
            assert abs(r[0] ** 2 * F[0, 1] / (r[1] ** 2 * F[1, 0]) - 1) < 1e-6


def test_a_sphere_in_line_behind_an_equal_one_is_hidden_and_a_bed_row_never_exceeds_one():
    in_line = [[0, 0, 0], [1.5, 0, 0], [3.0, 0, 0]]
    assert ray_trace(in_line, [0.5] * 3, 0, 1_000_000)[2] == 0.0
    # the soft edges of the lines at the blocker's rim let through 0.22 % of the factor
    hidden = view_factors(in_line, [0.5] * 3, cutoff=5.0, shadowing="beams")[0, 2]
    assert hidden < 0.005 * exact_view_factor(3.0, 0.5, 0.5)
    rng = np.random.default_rng(5)                     # polydisperse and jammed: row sums by the budget
    x = rng.random((400, 3)) * 6.0
    r = rng.uniform(0.2, 0.8, 400)
    sums = np.asarray(view_factors(x, r, box=[6.0, 6.0, 6.0], cutoff=4.0, shadowing="beams").sum(axis=1)).ravel()
    assert sums.max() <= 1.0 + 1e-12


def test_beam_patterns_fill_the_discs_evenly():
    """The lattice lines of every level lie in the unit discs and their first moments
    vanish to the lattice's resolution: no side of a beam favoured."""
    for rays in BEAM_RAYS:
        pattern = beam_pattern(rays)
        assert pattern.shape[0] == 4
        assert np.all(pattern[0] ** 2 + pattern[1] ** 2 <= 1.0 + 1e-12)
        assert np.all(pattern[2] ** 2 + pattern[3] ** 2 <= 1.0 + 1e-12)
        assert np.abs(pattern[:4].mean(axis=1)).max() < 4.0 / math.sqrt(16)
    with pytest.raises(ValueError, match="beam rays"):
        beam_pattern(48)
