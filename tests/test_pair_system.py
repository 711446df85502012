"""The radiation pair network's kernels against dense linear algebra: the pair sums
(gather_pairs, pair_weight_sums), the exchange and its flux over region B, the kept
pairs by row, the pair keys and the CG solve. Pairs to ghosts (partner >= n_owned)
count at the owned end only, as on a rank with neighbours."""
import math

import numpy as np
import pytest
from numba import njit

from decomposition.serial import SerialDomain
from pdem.ids import unordered_pair_key, unordered_pair_keys_of
from radiation.model import SIGMA, DeferredFlux, _exchange, _exchange_flux, chord_conductances, kept_by_row
from radiation.pair_system import gather_pairs, pair_weight_sums, solve_pair_system
from thermal.kernels import branch_share_in_region


def random_network(seed, n_owned=60, n_ghosts=25, pairs_per_row=6):
    """Distinct half pairs (i owned; j > i owned, or a ghost) with weights in (0, 1), by
    row (the last owned row has none)."""
    rng = np.random.default_rng(seed)
    n_total = n_owned + n_ghosts
    found = set()
    for i in range(n_owned - 1):
        for j in rng.choice(np.arange(i + 1, n_total), size=min(pairs_per_row, n_total - i - 1), replace=False):
            found.add((i, int(j)))
    pairs = np.array(sorted(found), dtype=np.int64)
    pi, pj = pairs[:, 0].astype(np.int32), pairs[:, 1].astype(np.int32)
    return pi, pj, rng.uniform(0.05, 1.0, len(pi)), n_owned, n_total


def row_starts(pi, n_owned):
    """The rows' starts of pairs by row (what kept_by_row gives the kernels)."""
    return np.concatenate([[0], np.cumsum(np.bincount(pi, minlength=n_owned))]).astype(np.int64)


def dense(pi, pj, w, n_owned, n_total):
    """W (owned rows, all columns): both ends of an owned pair, the owned end of a ghost's."""
    W = np.zeros((n_owned, n_total))
    for i, j, v in zip(pi, pj, w):
        W[i, j] += v
        if j < n_owned:
            W[j, i] += v
    return W


def test_the_pair_sums_are_the_dense_products():
    # a row's own sum is kept in a register, the partners' ends added as they come; a row
    # without pairs is left at zero
    pi, pj, w, n, n_total = random_network(3)
    values = np.random.default_rng(4).uniform(-1.0, 2.0, n_total)
    W = dense(pi, pj, w, n, n_total)
    out = np.full(n_total, np.nan)
    gather_pairs(row_starts(pi, n), pj, w, values, n, out)
    assert np.allclose(out[:n], W @ values, rtol=1e-13, atol=1e-13)
    sums = np.full(n, np.nan)
    pair_weight_sums(row_starts(pi, n), pj, w, n, sums)
    assert np.allclose(sums, W.sum(axis=1), rtol=1e-13, atol=0.0)


@njit
def reference_flux(pi, pj, AF, J, n_owned, x, shift, codes, height, b_lo, b_hi):
    flux = np.zeros(3)
    for k in range(pi.shape[0]):
        i, j = pi[k], pj[k]
        heat = AF[k] * (J[j] - J[i])
        d = x[i] - x[j] - shift[codes[k]]
        w = branch_share_in_region(x[i, 1], d[1], height, b_lo, b_hi) * (1.0 if j < n_owned else 0.5)
        flux += w * heat * d
    return flux


def test_the_exchange_is_the_dense_one_and_its_flux_weighs_every_branch():
    # positions across the whole height, some outside [0, H) (wrapped only at rebuilds),
    # region B in the middle: branches inside, outside, across its edges and across y = 0
    pi, pj, AF, n, n_total = random_network(5)
    starts = row_starts(pi, n)
    rng = np.random.default_rng(6)
    height, b_lo, b_hi = 10.0, 2.0, 8.0
    x = rng.uniform([0.0, -0.5, 0.0], [10.0, 10.5, 10.0], (n_total, 3))
    shift = np.zeros((27, 3))
    shift[:, 1] = (np.arange(27) // 3 % 3 - 1) * height        # the y images
    codes = rng.integers(0, 27, len(pi)).astype(np.int8)
    J = rng.uniform(1.0, 3.0, n_total)
    q, flux = np.zeros(n), np.zeros(3)
    _exchange(starts, pj, AF, J, n, q)
    _exchange_flux(starts, pj, AF, J, n, x, shift, codes, height, b_lo, b_hi, flux)
    W = dense(pi, pj, AF, n, n_total)
    assert np.allclose(q, W @ J - W.sum(axis=1) * J[:n], rtol=1e-12, atol=1e-12)
    expected = reference_flux(pi, pj, AF, J, n, x, shift, codes, height, b_lo, b_hi)
    assert np.allclose(flux, expected, rtol=1e-12, atol=1e-12 * np.abs(expected).max())
    # made when read, from the inputs left for it: the same sum
    deferred = DeferredFlux()
    deferred.defer(starts, pj, AF, J, n, x, shift, codes, height, b_lo, b_hi)
    assert np.array_equal(deferred.value, flux) and np.array_equal(deferred.value, flux)


@pytest.mark.parametrize("come_by_row", [False, True])
def test_kept_pairs_come_by_row_in_their_order_within_it(come_by_row):
    """Pairs in any order (carried over a rebuild) and pairs already by row (a fresh
    update's half list, copied without a branch) alike."""
    rng = np.random.default_rng(7)
    n_rows, count = 40, 500
    rows = rng.integers(0, n_rows, count).astype(np.int32)
    if come_by_row:
        rows = np.sort(rows)
    cols = rng.integers(0, 90, count).astype(np.int32)
    values = rng.uniform(0.0, 1.0, count)
    codes = rng.integers(0, 27, count).astype(np.int8)
    keep = rng.uniform(0.0, 1.0, count) > 0.3
    starts, *got = kept_by_row(rows, cols, values, codes, keep, n_rows)
    order = np.nonzero(keep)[0]
    order = order[np.argsort(rows[order], kind="stable")]
    assert np.array_equal(starts, row_starts(rows[order], n_rows))
    for array, out in zip((cols, values, codes), got):
        assert out.dtype == (np.float64 if array is values else array.dtype)
        assert np.array_equal(out, array[order])


def test_the_pair_keys_kernel_is_the_key_of_the_ids():
    rng = np.random.default_rng(8)
    ids = rng.choice(2 ** 31, size=5000, replace=False).astype(np.int64)
    ids[0] = 2 ** 31 - 1                  # the largest id
    rows, cols = rng.integers(0, 5000, 3000).astype(np.int32), rng.integers(0, 5000, 3000).astype(np.int32)
    assert np.array_equal(unordered_pair_keys_of(ids, rows, cols), unordered_pair_key(ids[rows], ids[cols]))


@pytest.mark.parametrize("spread", ["compact", "sparse", "one"])
def test_id_range_is_where_searchsorted_puts_an_id(spread):
    """id_range (the radiation's remap after a rebuild) against np.searchsorted for ids
    that are there, repeated (a ghost beside its owned copy), absent, below and above
    them all, for compact ids, ids spread over the whole id range, and a single one."""
    from numba import njit
    from pdem.ids import id_buckets, id_range
    rng = np.random.default_rng({"compact": 1, "sparse": 2, "one": 3}[spread])
    if spread == "compact":
        ids = rng.integers(100, 6000, 5000)
    elif spread == "sparse":
        ids = np.concatenate([rng.choice(2 ** 31, size=3000, replace=False), [0, 2 ** 31 - 1]])
    else:
        ids = np.array([7])
    ids = np.sort(np.concatenate([ids, ids[rng.integers(0, len(ids), len(ids) // 3)]])).astype(np.int64)
    lowest, shift, starts = id_buckets(ids)
    assert len(starts) <= len(ids) + 2           # O(ids), whatever their spread

    @njit
    def ranges(queries):
        out = np.empty((len(queries), 2), dtype=np.int64)
        for k in range(len(queries)):
            out[k, 0], out[k, 1] = id_range(queries[k], ids, lowest, shift, starts)
        return out

    queries = np.concatenate([ids, ids + 1, ids - 1, [ids.min() - 5, ids.max() + 5, ids.max() + 2 ** 20],
                              rng.integers(ids.min(), ids.max() + 1, 2000)]).astype(np.int64)
    got = ranges(queries)
    assert np.array_equal(got[:, 0], np.searchsorted(ids, queries))
    assert np.array_equal(got[:, 1], np.searchsorted(ids, queries + 1))
    assert np.any(got[:, 1] - got[:, 0] > 1) or spread == "one"      # repeated ids were asked for


@pytest.mark.parametrize("tolerance", [1e-6, 1e-12])
def test_the_pair_system_solve_meets_its_tolerance(tolerance):
    # diag x - W x = rhs with a strictly dominant diagonal (the radiosity's and the implicit
    # step's form): the residual below tolerance |rhs|, the solution the dense one's
    pi, pj, w, n, n_total = random_network(9)
    W = dense(pi, pj, w, n, n_total)
    diag = W.sum(axis=1) + np.random.default_rng(10).uniform(0.2, 2.0, n)
    rhs = np.random.default_rng(11).uniform(-1.0, 1.0, n)
    # one rank: the ghosts are fixed nodes at 0 (update_ghost_values leaves them)
    x, iterations = solve_pair_system(SerialDomain(), (row_starts(pi, n), pj, w), diag, rhs, n_total, np.zeros(n),
                                      tolerance, "test", "raise radiation.radiosity_tolerance")
    A = np.diag(diag) - W[:, :n]
    residual = np.linalg.norm(rhs - A @ x[:n])
    assert residual <= tolerance * np.linalg.norm(rhs)
    assert 0 < iterations < 200
    exact = np.linalg.solve(A, rhs)
    assert np.max(np.abs(x[:n] - exact)) <= 10.0 * tolerance * np.max(np.abs(exact)) + 1e-15
    assert math.isfinite(float(np.sum(x)))


def test_chord_conductances_and_their_sums_per_particle():
    """s_ij = sigma AF (T_i + T_j)(T_i^2 + T_j^2) for every pair, and their sums per
    owned particle over both ends of its pairs equal pair_weight_sums of s to the bit
    (what the implicit step's diagonal had taken a product for every thermal step)."""
    pi, pj, af, n, n_total = random_network(12)
    theta = np.random.default_rng(13).uniform(300.0, 1500.0, n_total)
    start = row_starts(pi, n)
    chords, sums = np.empty(len(pj)), np.full(n_total, np.nan)
    chord_conductances(start, pj, af, theta, chords, sums)
    ti, tj = theta[pi], theta[pj]
    assert np.allclose(chords, SIGMA * af * (ti + tj) * (ti * ti + tj * tj), rtol=1e-14, atol=0.0)
    expected = np.empty(n)
    pair_weight_sums(start, pj, chords, n, expected)
    assert np.array_equal(sums[:n], expected)
    both_ends = np.bincount(pi, chords, n_total) + np.bincount(pj, chords, n_total)
    assert np.allclose(sums[:n], both_ends[:n], rtol=1e-13, atol=0.0)
