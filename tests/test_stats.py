"""Steady-state detection (MSER-5) and batch-means errors against series whose answers
are known: AR(1) processes (exact mean and asymptotic variance of the mean), transients
of known length, weighted means (5.46)."""
import math

import numpy as np
import pytest

from pdem.stats import batch_means_error, mser_start, ratio_average, steady_average


def ar1(n, phi, sigma, rng, mean=0.0):
    """x_t = phi x_{t-1} + e_t, stationary from the first sample."""
    e = rng.normal(0.0, sigma, n)
    x = np.empty(n)
    x[0] = e[0] / math.sqrt(1 - phi * phi)
    for t in range(1, n):
        x[t] = phi * x[t - 1] + e[t]
    return x + mean


def test_batch_means_error_is_calibrated_on_ar1():
    """The standard error of the mean of AR(1) is sigma_x sqrt((1+phi)/((1-phi) n)); the
    batch-means estimate must match it on average (within 10 %: 300 replicas give ~3 %
    sampling scatter of the mean SE, the sqrt(n) batches a small downward bias), and the
    95 % intervals mean +- 1.96 SE must cover the true mean in 88-99 % of the replicas."""
    rng = np.random.default_rng(7)
    n, phi, sigma = 4000, 0.9, 1.0
    sigma_x = sigma / math.sqrt(1 - phi * phi)
    exact = sigma_x * math.sqrt((1 + phi) / (1 - phi) / n)
    errors, covered = [], 0
    for _ in range(300):
        x = ar1(n, phi, sigma, rng, mean=5.0)
        mean, err, n_eff = batch_means_error(x)
        errors.append(err)
        covered += abs(mean - 5.0) <= 1.96 * err
    assert np.mean(errors) == pytest.approx(exact, rel=0.10)
    assert 0.88 <= covered / 300 <= 0.99
    # effective samples: n (1 - phi) / (1 + phi) for AR(1)
    assert n_eff == pytest.approx(n * (1 - phi) / (1 + phi), rel=0.35)


def test_white_noise_has_as_many_independent_samples_as_samples():
    rng = np.random.default_rng(1)
    ratios = [batch_means_error(rng.normal(size=2500))[2] / 2500 for _ in range(50)]
    assert np.mean(ratios) == pytest.approx(1.0, rel=0.15)


@pytest.mark.parametrize("transient", [200, 600])
def test_mser_truncates_a_known_transient(transient):
    """An exponential start-up of amplitude 50 sigma decaying over `transient`/5 samples on
    top of stationary noise: MSER-5 must cut at least to where the bias falls below the
    noise (~3 time constants) and not far beyond the transient; the truncated mean then
    lies within 3 standard errors of the true one (the untruncated one is off by more)."""
    rng = np.random.default_rng(transient)
    n = 3000
    tau = transient / 5
    t = np.arange(n)
    x = 10.0 + ar1(n, 0.5, 1.0, rng) + 50.0 * np.exp(-t / tau)
    start, steady = mser_start(x)
    assert steady
    assert 2.5 * tau <= start <= 1.5 * transient
    avg = steady_average("x", x, t)
    assert abs(avg.mean - 10.0) <= 3 * avg.error
    naive_mean, _, _ = batch_means_error(x)
    assert abs(naive_mean - 10.0) > 3 * avg.error      # without truncation the bias exceeds the error bar


def test_a_series_still_drifting_is_not_steady():
    x = np.linspace(0.0, 10.0, 1000) + np.random.default_rng(2).normal(0, 0.1, 1000)
    assert not mser_start(x)[1]
    assert not steady_average("x", x, np.arange(1000)).steady


def test_weighted_mean_is_the_count_weighted_mean_of_5_46():
    """q^av = sum_k q_k N_k / sum_k N_k, exactly (no truncation)."""
    rng = np.random.default_rng(3)
    q = rng.normal(2.0, 1.0, 500)
    counts = rng.integers(50, 150, 500).astype(float)
    avg = steady_average("q", q, np.arange(500), counts, start_index=0)
    assert avg.mean == pytest.approx(np.sum(q * counts) / np.sum(counts), rel=1e-13)
    # and a weighted series whose heavy samples sit high gives a higher mean than the plain one
    counts_biased = np.where(q > 2.0, 200.0, 10.0)
    assert steady_average("q", q, np.arange(500), counts_biased, start_index=0).mean > q.mean() + 0.5


def test_ratio_of_means_and_its_error():
    """mu = <tau>/<p> of two correlated series: the ratio of the means, and an error that
    matches the spread of the ratio over independent replicas (within 25 %)."""
    rng = np.random.default_rng(4)
    ratios, errors = [], []
    for _ in range(200):
        p = 10.0 + ar1(2000, 0.8, 1.0, rng)
        tau = 0.4 * p + ar1(2000, 0.8, 0.3, rng)
        avg = ratio_average("mu", tau, p, np.arange(2000), 0)
        assert avg.mean == pytest.approx(np.mean(tau) / np.mean(p), rel=1e-12)
        ratios.append(avg.mean)
        errors.append(avg.error)
    assert np.mean(ratios) == pytest.approx(0.4, abs=3 * np.std(ratios) / math.sqrt(200))
    assert np.mean(errors) == pytest.approx(np.std(ratios), rel=0.25)


def test_short_and_constant_series():
    avg = steady_average("c", np.full(100, 3.0), np.arange(100))
    assert avg.mean == 3.0 and avg.error == 0.0 and avg.steady
    short = steady_average("s", np.array([1.0, 2.0, 3.0]), np.arange(3))
    assert short.mean == pytest.approx(2.0) and math.isnan(short.error)
