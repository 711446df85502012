"""The exact unshadowed view factor between two spheres.

F_ij = (1/2) int_0^pi F_d(theta) sin(theta) d theta: the view factor from a surface element
of sphere i at polar angle theta (from the line of centres) to sphere j, averaged over i's
surface (axial symmetry reduces the double area integral to one dimension). F_d is the
closed form for a planar element and a sphere (Howell, Menguc & Siegel, *Thermal Radiation
Heat Transfer*, catalogue of configuration factors: "differential planar element to
sphere", fully and partly above the element's plane): with H = h / r_j the distance to j's
centre in j's radii and lambda the angle between the element's normal and that line,
  F_d = cos(lambda) / H^2                                  (j wholly above the plane)
  F_d = 1/2 - asin(sqrt(H^2-1) / (H sin lambda)) / pi
        + [cos(lambda) acos(-sqrt(H^2-1) cot lambda) - sqrt(H^2-1) sqrt(1 - H^2 cos^2 lambda)] / (pi H^2)
and 0 once j is wholly below it. In theta the three pieces meet where
cos theta = (r_i + r_j)/D and (r_i - r_j)/D; each is integrated by Gauss-Legendre (the
partial piece through a cosine map that smooths its square-root ends), to ~1e-9 relative.
Reciprocity A_i F_ij = A_j F_ji then holds to that accuracy (tested), unlike the
dissertation's fit of the corrected solid angle (5.21-5.24), which is kept as
`radiation.solid_angle = "fit"`.
"""
import math

import numpy as np

from pdem.jit import inline, kernel

_NODES, _WEIGHTS = np.polynomial.legendre.leggauss(48)


@inline
def element_to_sphere(h, cos_l, r_j):
    """View factor from a planar surface element to a sphere of radius r_j whose centre is
    at distance h, its normal at angle lambda (cos_l) to the line towards the centre."""
    big = h / r_j
    root = math.sqrt(max(big * big - 1.0, 0.0))
    if cos_l * big >= 1.0:
        return cos_l / (big * big)
    if cos_l * big <= -1.0:
        return 0.0
    sin_l = math.sqrt(max(1.0 - cos_l * cos_l, 1e-300))
    first = math.asin(min(1.0, root / (big * sin_l)))
    inner = max(-1.0, min(1.0, -root * cos_l / sin_l))
    third = cos_l * math.acos(inner) - root * math.sqrt(max(1.0 - big * big * cos_l * cos_l, 0.0))
    return max(0.0, 0.5 - first / math.pi + third / (math.pi * big * big))


@inline
def _element(theta, distance, r_i, r_j):
    c, s = math.cos(theta), math.sin(theta)
    h = math.sqrt(max(r_i * r_i + distance * distance - 2.0 * r_i * distance * c, 1e-300))
    return element_to_sphere(h, (distance * c - r_i) / h, r_j) * s


@kernel
def exact_view_factor(distance, r_i, r_j):
    """F_ij of two non-overlapping spheres (centre distance >= r_i + r_j; overlapping
    pairs are taken at contact)."""
    distance = max(distance, r_i + r_j)
    theta_full = math.acos(min(1.0, (r_i + r_j) / distance))
    theta_none = math.acos(max(-1.0, min(1.0, (r_i - r_j) / distance)))
    total = 0.0
    half = 0.5 * theta_full            # j wholly above the element's plane: smooth
    for k in range(_NODES.shape[0]):
        total += _WEIGHTS[k] * half * _element(half * (_NODES[k] + 1.0), distance, r_i, r_j)
    span = theta_none - theta_full     # partly visible: theta = a + span (1 - cos t)/2, t in [0, pi]
    for k in range(_NODES.shape[0]):
        t = 0.5 * math.pi * (_NODES[k] + 1.0)
        theta = theta_full + 0.5 * span * (1.0 - math.cos(t))
        total += _WEIGHTS[k] * 0.5 * math.pi * 0.5 * span * math.sin(t) * _element(theta, distance, r_i, r_j)
    return 0.5 * total


# The table: G = F / F_far with F_far = (r_j / 2D)^2 (G -> 1 far away), on a regular grid in
# w = sqrt(1 - (r_i + r_j)/D) (smooth through contact, where F has a square-root onset in
# the gap) and u = ln(r_j / r_i) over [-ln 14, ln 14] (so ratios 0.1-10 stay interior), and
# Catmull-Rom bicubic between the nodes: within 2e-7 of the quadrature for ratios 0.1-10 at
# any distance (tested); ratios beyond the table take the quadrature itself.
TABLE_W, TABLE_U = 161, 97
U_MAX = math.log(14.0)


@kernel
def build_table():
    table = np.empty((TABLE_W, TABLE_U))
    for a in range(TABLE_W):
        w = a / (TABLE_W - 1)
        t = 1.0 - w * w
        for b in range(TABLE_U):
            q = math.exp(-U_MAX + 2.0 * U_MAX * b / (TABLE_U - 1))
            if t <= 0.0:
                table[a, b] = 1.0
            else:
                far = q * q * t * t / (4.0 * (1.0 + q) ** 2)
                table[a, b] = exact_view_factor((1.0 + q) / t, 1.0, q) / far
    return table


@inline
def _catmull_rom(p0, p1, p2, p3, x):
    return p1 + 0.5 * x * (p2 - p0 + x * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3 + x * (3.0 * (p1 - p2) + p3 - p0)))


@inline
def tabulated_view_factor_u(distance, r_i, r_j, u, table):
    """tabulated_view_factor with u = ln(r_j / r_i) given (a run keeps ln r per particle)."""
    distance = max(distance, r_i + r_j)
    if abs(u) >= 0.98 * U_MAX:
        return exact_view_factor(distance, r_i, r_j)
    t = (r_i + r_j) / distance
    fw = math.sqrt(max(1.0 - t, 0.0)) * (TABLE_W - 1)
    fu = (u + U_MAX) / (2.0 * U_MAX) * (TABLE_U - 1)
    i = min(max(int(fw), 0), TABLE_W - 2)
    j = min(max(int(fu), 0), TABLE_U - 2)
    x, y = fw - i, fu - j
    j0, j1 = max(j - 1, 0), j
    j2, j3 = min(j + 1, TABLE_U - 1), min(j + 2, TABLE_U - 1)
    i0, i3 = max(i - 1, 0), min(i + 2, TABLE_W - 1)
    if y == 0.0:         # on a node in u (equal spheres: u = 0), where the spline is that node's value exactly
        g0, g1, g2, g3 = table[i0, j1], table[i, j1], table[i + 1, j1], table[i3, j1]
    else:
        g0 = _catmull_rom(table[i0, j0], table[i0, j1], table[i0, j2], table[i0, j3], y)
        g1 = _catmull_rom(table[i, j0], table[i, j1], table[i, j2], table[i, j3], y)
        g2 = _catmull_rom(table[i + 1, j0], table[i + 1, j1], table[i + 1, j2], table[i + 1, j3], y)
        g3 = _catmull_rom(table[i3, j0], table[i3, j1], table[i3, j2], table[i3, j3], y)
    g = _catmull_rom(g0, g1, g2, g3, x)
    half = 0.5 * r_j / distance        # F_far = q^2 t^2 / (4 (1 + q)^2) = (r_j / 2D)^2
    return g * half * half


EQUAL_COLUMN = (TABLE_U - 1) // 2      # u = 0: equal spheres, on a node (tabulated_view_factor_u's y == 0)


@inline
def tabulated_view_factor_equal(distance, r, column):
    """tabulated_view_factor_u of two spheres of radius r, from `column` = the table's
    contiguous column EQUAL_COLUMN: the same value, without branches."""
    distance = max(distance, r + r)
    fw = math.sqrt(max(1.0 - (r + r) / distance, 0.0)) * (TABLE_W - 1)
    i = min(max(int(fw), 0), TABLE_W - 2)
    g = _catmull_rom(column[max(i - 1, 0)], column[i], column[i + 1], column[min(i + 2, TABLE_W - 1)], fw - i)
    half = 0.5 * r / distance
    return g * half * half


@inline
def tabulated_view_factor(distance, r_i, r_j, table):
    return tabulated_view_factor_u(distance, r_i, r_j, math.log(r_j / r_i), table)


_TABLE = []


def table():
    """The tabulated G, built on first use (~0.4 s)."""
    if not _TABLE:
        _TABLE.append(build_table())
    return _TABLE[0]
