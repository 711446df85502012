"""Steady-state averages of time series, with standard errors.

Start of the statistical steady state: MSER-5 (White 1997; White, Cobb & Spratt
2000, "A comparison of five steady-state truncation heuristics", Simulation Modelling
Practice and Theory 8, 209): batch means of 5 samples Z_j (weights W_j), and the
truncation k (in batches, at most half the series) that minimises
    MSER(k) = sum_{j>k} W_j (Z_j - Zbar_k)^2 / (sum_{j>k} W_j)^2,
the squared standard error of the truncated mean if the batches were independent.
A minimum in the second half means the run never settled: `steady` is False.

Standard error: non-overlapping batch means after the truncation, with b = floor(sqrt(m))
batches of floor(m / b) samples (the square-root rule, a consistent estimator:
Flegal & Jones 2010, Ann. Stat. 38, 1034). Weighted series (the fluxes of region B,
weighted by its particle count as in 5.46) use the ratio estimator over the batches.
The number of independent samples is the sample variance over the squared standard
error (the effective sample size, m / (2 tau_int)).
"""
import math
from dataclasses import asdict, dataclass

import numpy as np

MSER_BATCH = 5
MIN_SAMPLES = 8        # below this after truncation no error is given (nan)


@dataclass
class Average:
    name: str
    start_step: int          # first step of the steady window
    start_index: int         # first sample of the steady window
    mean: float
    error: float             # standard error of the mean (batch means)
    n_samples: int           # samples in the steady window
    n_independent: float     # effective sample size
    steady: bool             # False: MSER found no steady state in the first half of the run

    def as_dict(self):
        return asdict(self)


def _weights(values, weights):
    return np.ones(len(values)) if weights is None else np.asarray(weights, dtype=np.float64)


def _batch(values, weights, size):
    """Weighted means and total weights of consecutive batches of `size` samples
    (the last incomplete batch dropped)."""
    n = (len(values) // size) * size
    v = values[:n].reshape(-1, size)
    w = weights[:n].reshape(-1, size)
    total = w.sum(axis=1)
    means = np.divide((v * w).sum(axis=1), total, out=np.zeros(len(total)), where=total > 0)
    return means, total


def mser_start(values, weights=None, batch=MSER_BATCH):
    """(first steady sample index, steady?) by MSER-`batch`."""
    values = np.asarray(values, dtype=np.float64)
    weights = _weights(values, weights)
    z, w = _batch(values, weights, batch)
    nb = len(z)
    if nb < 4:
        return 0, False
    # suffix sums: for every truncation k the weighted mean and sum of squares of z[k:]
    sw = np.cumsum((w)[::-1])[::-1]
    swz = np.cumsum((w * z)[::-1])[::-1]
    swz2 = np.cumsum((w * z * z)[::-1])[::-1]
    half = nb // 2
    with np.errstate(divide="ignore", invalid="ignore"):
        mean = swz[:half + 1] / sw[:half + 1]
        ss = np.maximum(swz2[:half + 1] - sw[:half + 1] * mean * mean, 0.0)
        mser = ss / sw[:half + 1] ** 2
    mser = np.where(np.isfinite(mser), mser, np.inf)
    k = int(np.argmin(mser))
    # ties (a constant series): the earliest; a minimum at the very end of the allowed
    # half says the transient may not be over
    return k * batch, k < half


def batch_means_error(values, weights=None):
    """(weighted mean, standard error, effective sample size) of a stationary series."""
    values = np.asarray(values, dtype=np.float64)
    weights = _weights(values, weights)
    m = len(values)
    total = weights.sum()
    if m == 0 or total <= 0:
        return math.nan, math.nan, 0.0
    mean = float(np.sum(weights * values) / total)
    if m < MIN_SAMPLES:
        return mean, math.nan, float(m)
    n_batches = max(int(math.isqrt(m)), 2)
    z, w = _batch(values, weights, m // n_batches)
    # ratio estimator: var(sum w z / sum w) over the batches
    wbar = w.mean()
    var_mean = np.sum((w / wbar) ** 2 * (z - mean) ** 2) / (len(z) * (len(z) - 1)) if wbar > 0 else math.nan
    error = math.sqrt(var_mean) if var_mean >= 0 else math.nan
    sample_var = float(np.sum(weights * (values - mean) ** 2) / total)
    if error > 0:
        n_eff = min(float(m), max(1.0, sample_var / (error * error)))
    else:
        n_eff = float(m)      # a constant series: every sample is as good as independent
    return mean, error, n_eff


def steady_average(name, values, steps, weights=None, start_index=None):
    """MSER start (unless given) and batch-means error of one scalar series."""
    values = np.asarray(values, dtype=np.float64)
    steady = True
    if start_index is None:
        start_index, steady = mser_start(values, weights)
    w = None if weights is None else np.asarray(weights, dtype=np.float64)[start_index:]
    mean, error, n_eff = batch_means_error(values[start_index:], w)
    start_step = int(steps[start_index]) if len(steps) > start_index else -1
    return Average(name, start_step, int(start_index), mean, error, len(values) - start_index, n_eff, bool(steady))


def ratio_average(name, numerator, denominator, steps, start_index):
    """<a> / <b> over the same steady window, its error by the delta method on the
    batch means: var(r) = var(mean(a - r b)) / <b>^2."""
    a = np.asarray(numerator, dtype=np.float64)[start_index:]
    b = np.asarray(denominator, dtype=np.float64)[start_index:]
    mean_b = float(np.mean(b)) if len(b) else math.nan
    if not len(a) or mean_b == 0.0:
        return Average(name, -1, start_index, math.nan, math.nan, len(a), 0.0, False)
    r = float(np.mean(a)) / mean_b
    _, err_resid, n_eff = batch_means_error(a - r * b)
    return Average(name, int(steps[start_index]), int(start_index), r, abs(err_resid / mean_b),
                   len(a), n_eff, True)
