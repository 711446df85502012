"""Linear systems over the radiation pair network, solved across ranks.

Both the grey radiosity and the implicit radiative step lead to
    diag_i x_i - sum_j w_ij x_j = rhs_i      (owned i; j owned or ghost)
with symmetric pair weights w_ij >= 0 and diag_i > sum_j w_ij: a symmetric,
strictly diagonally dominant M-matrix, so conjugate gradients with the diagonal
as preconditioner converge. Ghost values come from their owners before every
product; the convergence test uses global sums, so every rank takes the same
number of iterations. Ranks only through `domain`.
"""
import math

import numpy as np

from pdem.errors import RunError
from pdem.jit import as_index, kernel


@kernel
def gather_pairs(start, pair_j, weight, values, n_owned, out):
    """out_i = sum_j w_ij values_j over the pairs of every owned i (both ends of a
    pair of two owned particles; the owned end of a pair with a ghost). out has a row
    for every index of values; the ghosts' rows are left holding sums nothing reads.
    The pairs come by row, row i's in start[i]:start[i+1] (kept_by_row): a row's own
    sum is kept in a register and added once per row, and the partner's end is added
    without asking whether it is owned (ghosts' rows exist), so the loop carries no
    chain of stores and loads and no unforeseen branch (2.0x faster on 2.6 million
    pairs). By row starts rather than a row per pair: 4 bytes a pair less to hold and
    read, 0.88x the time (5.2 million pairs)."""
    out[:] = 0.0
    for i in range(n_owned):
        begin, end = as_index(start[i]), as_index(start[i + 1])
        if end == begin:
            continue
        own = 0.0
        value_i = values[i]
        for k in range(begin, end):
            j = as_index(pair_j[k])
            w = weight[k]
            own += w * values[j]
            out[j] += w * value_i
        out[i] += own


def pair_weight_sums(start, pair_j, weight, n_owned, out):
    """out_i = sum_j w_ij for every owned i (out: the owned rows): gather_pairs of ones."""
    n_total = max(n_owned, int(pair_j.max()) + 1) if len(pair_j) else n_owned
    full = np.empty(n_total)
    gather_pairs(start, pair_j, weight, np.ones(n_total), n_owned, full)
    out[:] = full[:n_owned]


@kernel
def system_product(diag, p, gathered, q, n):
    """q = diag p - W p on the owned rows (gathered: W p) and its dot product with p."""
    pq = 0.0
    for i in range(n):
        q[i] = diag[i] * p[i] - gathered[i]
        pq += p[i] * q[i]
    return pq


@kernel
def cg_update(x, r, work, q, diag, alpha, n):
    """x += alpha work, r -= alpha q on the owned rows in one pass; returns (r . z,
    r . r) with z = r / diag (the preconditioned residual, not stored)."""
    rz, rr = 0.0, 0.0
    for i in range(n):
        x[i] += alpha * work[i]
        r[i] -= alpha * q[i]
        rz += r[i] * r[i] / diag[i]
        rr += r[i] * r[i]
    return rz, rr


@kernel
def cg_direction(work, r, diag, beta, n):
    """work = r / diag + beta work on the owned rows."""
    for i in range(n):
        work[i] = r[i] / diag[i] + beta * work[i]


def solve_pair_system(domain, pairs, diag, rhs, n_total, x0, tolerance, what, remedy, max_iterations=1000):
    """x (owned then ghosts, ghosts refreshed) with diag x - W x = rhs on the owned
    rows, to a residual below `tolerance` times that of x = 0 (preconditioned CG).
    pairs: (row starts, pair_j, w) as gather_pairs takes them. Raises RunError naming
    `what`, with `remedy` (the scene key that helps), if it does not converge.
    An iteration is one product (gather_pairs), three passes over the owned rows
    (system_product, cg_update, cg_direction: no temporaries) and two reductions, the
    residual's two norms in one: at 500,000 rows per rank the numpy expressions and a
    third reduction had cost 40 % as much as the products."""
    start, pair_j, w = pairs
    n = len(diag)
    x = np.zeros(n_total)
    x[:n] = x0
    work = np.zeros(n_total)
    gathered = np.empty(n_total)
    q = np.empty(n)

    def product(p):
        """q = (diag - W) p; returns p . q over this rank's rows."""
        domain.update_ghost_values(p)
        gather_pairs(start, pair_j, w, p, n, gathered)
        return system_product(diag, p, gathered, q, n)

    product(x)
    r = rhs - q
    rhs_norm2, rz, rr = domain.sum(np.array([float(rhs @ rhs), float(r @ (r / diag)), float(r @ r)]))
    scale = math.sqrt(rhs_norm2)
    if scale == 0.0:
        scale = 1.0
    cg_direction(work, r, diag, 0.0, n)
    for iteration in range(max_iterations + 1):
        if math.sqrt(rr) <= tolerance * scale:
            domain.update_ghost_values(x)
            return x, iteration
        alpha = rz / domain.sum(product(work))
        rz_old = rz
        rz, rr = domain.sum(np.array(cg_update(x, r, work, q, diag, alpha, n)))
        cg_direction(work, r, diag, rz / rz_old, n)
    raise RunError(f"{what} did not converge to {tolerance:g} in {max_iterations} iterations; "
                   f"{remedy}", collective=True)     # reduced residuals: alike on every rank
