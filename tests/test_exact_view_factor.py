"""The exact two-sphere view factor (radiation/exact.py): reciprocity A_i F_ij = A_j F_ji
to round-off for radius ratios 0.1-10, the far-field limit (r_j / 2D)^2, its quadrature
against scipy's adaptive one, and Monte-Carlo ray tracing for touching equal spheres; and
what the dissertation's fit errs by against it (the reason `radiation.solid_angle = exact`
exists)."""
import math

import numpy as np
import pytest
from scipy.integrate import quad

from radiation import view_factors
from radiation.exact import element_to_sphere, exact_view_factor
from radiation.view_factors import cap_fraction
from raytrace import ray_trace

RATIOS = (0.1, 0.3, 1.0, 3.0, 10.0)
GAPS = (0.0, 0.05, 0.5, 2.0, 8.0)       # surface gap in the smaller radius


def pair(q, gap):
    r_i, r_j = 1.0, q
    return r_i + r_j + gap * min(r_i, r_j), r_i, r_j


@pytest.mark.parametrize("q", RATIOS)
def test_reciprocity_to_round_off(q):
    for gap in GAPS:
        distance, r_i, r_j = pair(q, gap)
        a = r_i ** 2 * exact_view_factor(distance, r_i, r_j)
        b = r_j ** 2 * exact_view_factor(distance, r_j, r_i)
        assert a == pytest.approx(b, rel=1e-12)


def test_far_field_and_adaptive_quadrature():
    for distance in (50.0, 200.0):
        assert exact_view_factor(distance, 1.0, 1.0) == pytest.approx((1.0 / (2 * distance)) ** 2, rel=1e-3)

    def integrand(theta, distance, r_i, r_j):
        c, s = math.cos(theta), math.sin(theta)
        h = math.sqrt(r_i * r_i + distance * distance - 2 * r_i * distance * c)
        return element_to_sphere(h, (distance * c - r_i) / h, r_j) * s

    for q in RATIOS:
        for gap in GAPS:
            distance, r_i, r_j = pair(q, gap)
            t1 = math.acos(min(1.0, (r_i + r_j) / distance))
            t2 = math.acos(max(-1.0, min(1.0, (r_i - r_j) / distance)))
            reference = 0.5 * sum(quad(integrand, a, b, args=(distance, r_i, r_j), epsabs=0, epsrel=1e-12,
                                       limit=400)[0] for a, b in ((0.0, t1), (t1, t2)))
            assert exact_view_factor(distance, r_i, r_j) == pytest.approx(reference, rel=1e-9)


def test_touching_equal_spheres_against_ray_tracing():
    """4e6 rays: a standard error of 0.16 % of F; the exact value lies within 3 of them."""
    traced = ray_trace([[0, 0, 0], [1.0, 0, 0]], [0.5, 0.5], 0, 4_000_000, seed=2)[1]
    sigma = math.sqrt(traced * (1 - traced) / 4_000_000)
    assert abs(exact_view_factor(1.0, 0.5, 0.5) - traced) < 3 * sigma


def test_what_the_fit_errs_by():
    """The fit of 5.21-5.24 is within 1.3 % for equal spheres but errs by more than 20 % for a
    large sphere's factor to a touching sphere ten times smaller."""
    equal = max(abs(cap_fraction(*pair(1.0, g))[0] / exact_view_factor(*pair(1.0, g)) - 1) for g in GAPS)
    assert equal < 0.013
    assert cap_fraction(*pair(0.1, 0.0))[0] / exact_view_factor(*pair(0.1, 0.0)) - 1 > 0.2


def test_exact_view_factors_of_a_pair_are_reciprocal():
    x, r = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]]), np.array([1.0, 0.3])
    fit = view_factors(x, r, cutoff=10.0, solid_angle="fit").toarray()
    exact = view_factors(x, r, cutoff=10.0).toarray()            # the default
    assert r[0] ** 2 * exact[0, 1] == pytest.approx(r[1] ** 2 * exact[1, 0], rel=1e-9)
    assert abs(r[0] ** 2 * fit[0, 1] / (r[1] ** 2 * fit[1, 0]) - 1) > 0.01


def test_the_table_matches_the_quadrature():
    """2,000 random pairs, radius ratios 0.1-10, gaps from contact to 20 sums of radii: the
    tabulated factor (what a run uses) within 1e-6 of the quadrature (measured: 2e-7)."""
    from radiation.exact import table, tabulated_view_factor
    rng = np.random.default_rng(5)
    grid = table()
    worst = 0.0
    for _ in range(2000):
        q = math.exp(rng.uniform(math.log(0.1), math.log(10.0)))
        distance = (1.0 + q) * (1.0 + rng.exponential(2.0))
        worst = max(worst, abs(tabulated_view_factor(distance, 1.0, q, grid) / exact_view_factor(distance, 1.0, q) - 1))
    assert worst < 1e-6


def test_the_equal_spheres_column_gives_the_tables_values():
    """row_view_factors takes equal spheres' factors from the table's column u = 0 in a
    branch-free loop: the same values as the general lookup, at contact, overlapping,
    between the nodes and beyond the table's far end, for two radii."""
    from numba import njit
    from radiation.exact import EQUAL_COLUMN, table, tabulated_view_factor_equal, tabulated_view_factor_u
    general = njit(lambda d, r, t: tabulated_view_factor_u(d, r, r, 0.0, t))
    equal = njit(lambda d, r, c: tabulated_view_factor_equal(d, r, c))
    column = np.ascontiguousarray(table()[:, EQUAL_COLUMN])
    for r in (0.5, 1.7):
        for d in np.concatenate([[1.5 * r, 2 * r], 2 * r * (1 + np.geomspace(1e-9, 30, 400))]):
            assert equal(d, r, column) == pytest.approx(general(d, r, table()), rel=1e-15, abs=0.0), (r, d)
