"""Heat kernels over arrays: shells solved implicitly per particle, contacts explicitly
and pairwise. Owned particles first, ghosts after; no ranks here.

Radial model: n shells of equal thickness dr = R/n, nodes at the shell centres,
conservative finite volumes (second order in space), backward Euler in time: an
M-matrix per particle, so temperatures obey the maximum principle for any step
and any Biot number. The surface node has no capacity: the heat Q arriving by
contact and the transfer to the fluid meet there, so
    T_s = (g T_last + h T_f + Q/A) / (g + h),  g = 2 lambda/dr, h = alpha,
and the stored energy changes by exactly dt (Q - alpha A (T_s - T_f)).
"""
import math

import numpy as np

from pdem.jit import inline, kernel


@kernel
def advance_shells(T, n_owned, radius, rho_c, lam, alpha, T_f, q_ext, dt, T_surface, transfer, response):
    """One implicit step of every owned particle's shells (T: n x shells, in place).
    alpha: transfer coefficient per particle; q_ext: heat arriving at each surface
    [W]. Fills T_surface and transfer (heat to the fluid [W], at the new time), and,
    if `response` has n_owned entries, dT_surface/dq_ext [K/W] (the step is linear in q_ext)."""
    want_response = response.shape[0] == n_owned
    shells = T.shape[1]
    # unit-sphere geometry, scaled per particle: volume 4/3 pi R^3 vol[k],
    # conductance between shells k-1 and k: 4 pi lam R k^2 / shells
    vol = np.empty(shells)
    face = np.empty(shells + 1)
    for k in range(shells):
        vol[k] = (4.0 / 3.0) * math.pi * ((k + 1.0) ** 3 - k ** 3) / shells ** 3
    for k in range(shells + 1):
        face[k] = 4.0 * math.pi * lam * k * k / shells
    face[shells] = 0.0
    if shells == 1:       # lumped: uniform temperature
        for i in range(n_owned):
            R = radius[i]
            area = 4.0 * math.pi * R * R
            h = alpha[i]
            cap = rho_c[i] * (4.0 / 3.0) * math.pi * R ** 3 / dt
            t_new = (cap * T[i, 0] + q_ext[i] + h * area * T_f) / (cap + h * area)
            T[i, 0] = t_new
            T_surface[i] = t_new
            transfer[i] = h * area * (t_new - T_f)
            if want_response:
                response[i] = 1.0 / (cap + h * area)
        return
    # radial: the tridiagonal systems of all particles solved side by side (k outer,
    # particles inner: the recurrences run along k, the arithmetic vectorises over i)
    B = np.empty((shells, n_owned))
    D = np.empty((shells, n_owned))
    G_s = np.empty(n_owned)
    g = np.empty(n_owned)
    for i in range(n_owned):
        R = radius[i]
        g[i] = 2.0 * lam * shells / R          # 2 lambda / dr
        G_s[i] = 4.0 * math.pi * R * R * g[i] * alpha[i] / (g[i] + alpha[i])
    for k in range(shells):
        for i in range(n_owned):
            R = radius[i]
            cap = rho_c[i] * R ** 3 / dt * vol[k]
            B[k, i] = cap + R * (face[k] + face[k + 1])
            D[k, i] = cap * T[i, k]
    for i in range(n_owned):
        B[shells - 1, i] += G_s[i]
        D[shells - 1, i] += G_s[i] * T_f + g[i] / (g[i] + alpha[i]) * q_ext[i]
    for k in range(1, shells):                 # forward elimination, off-diagonals -R face[k]
        for i in range(n_owned):
            off = radius[i] * face[k]
            w = off / B[k - 1, i]
            B[k, i] -= w * off
            D[k, i] += w * D[k - 1, i]
    if want_response:     # a unit q_ext enters only the last row, which no elimination step scales
        for i in range(n_owned):
            share = g[i] / (g[i] + alpha[i])
            response[i] = (g[i] * share / B[shells - 1, i] + 1.0 / (4.0 * math.pi * radius[i] ** 2)) / (g[i] + alpha[i])
    for i in range(n_owned):
        D[shells - 1, i] /= B[shells - 1, i]
    for k in range(shells - 2, -1, -1):        # back substitution, D becomes the solution
        for i in range(n_owned):
            D[k, i] = (D[k, i] + radius[i] * face[k + 1] * D[k + 1, i]) / B[k, i]
    for i in range(n_owned):
        for k in range(shells):
            T[i, k] = D[k, i]
        area = 4.0 * math.pi * radius[i] ** 2
        T_surface[i] = (g[i] * D[shells - 1, i] + alpha[i] * T_f + q_ext[i] / area) / (g[i] + alpha[i])
        transfer[i] = alpha[i] * area * (T_surface[i] - T_f)


@kernel
def shell_energy(T, n_owned, radius, rho_c):
    """Thermal energy sum rho c_p V_k T_k of the owned particles [J]."""
    shells = T.shape[1]
    total = 0.0
    for i in range(n_owned):
        dr = radius[i] / shells
        for k in range(shells):
            total += rho_c[i] * (4.0 / 3.0) * math.pi * dr ** 3 * ((k + 1.0) ** 3 - k ** 3) * T[i, k]
    return total


@kernel
def volume_mean(T, n_owned):
    """Volume-averaged temperature of each owned particle (equal-thickness shells)."""
    shells = T.shape[1]
    out = np.empty(n_owned)
    for i in range(n_owned):
        s = 0.0
        for k in range(shells):
            s += ((k + 1.0) ** 3 - k ** 3) * T[i, k]
        out[i] = s / shells ** 3
    return out


@kernel
def hold_regions(T, n_owned, x, mass, radius, rho_c, height, thickness, T_bottom, T_top, T_surface):
    """Particles whose centre lies within `thickness` of y = 0 or y = H are held at
    T_bottom or T_top in every shell; returns the energy that took [J]."""
    shells = T.shape[1]
    added = 0.0
    for i in range(n_owned):
        y = x[i, 1] - height * math.floor(x[i, 1] / height)
        if y < thickness:
            target = T_bottom
        elif y >= height - thickness:
            target = T_top
        else:
            continue
        dr = radius[i] / shells
        for k in range(shells):
            added += rho_c[i] * (4.0 / 3.0) * math.pi * dr ** 3 * ((k + 1.0) ** 3 - k ** 3) * (target - T[i, k])
            T[i, k] = target
        T_surface[i] = target
    return added


@inline
def add_pair_heat(q, conductance, i, j, n_owned, heat, g):
    """heat into i, out of j (when j is owned here), and the pair conductance to
    both for the coupling check; returns whether j is owned."""
    q[i] += heat
    conductance[i] += g
    owned = j < n_owned
    if owned:
        q[j] -= heat
        conductance[j] += g
    return owned


@inline
def branch_share_in_region(y, dy, height, b_lo, b_hi):
    """Fraction of the branch from y - dy to y (y wrapped into [0, height)) inside
    b_lo <= y < b_hi: the weight of a pair in the volume average over region B."""
    y_i = y - height * math.floor(y / height)
    lo, hi = min(y_i, y_i - dy), max(y_i, y_i - dy)
    if hi - lo > 1e-12 * height:
        # a branch across a periodic y face lies partly in the images of B below and
        # above; counting them makes the weight the same whichever end is i
        inside = 0.0
        for image in (-height, 0.0, height):
            inside += max(0.0, min(hi, b_hi + image) - max(lo, b_lo + image))
        return inside / (hi - lo)
    return 1.0 if b_lo <= y_i < b_hi else 0.0


@kernel
def contact_heat(x, radius, n_owned, nbr_start, nbr_j, nbr_image, shift_table, T_surface, lam, q,
                 conductance, height, b_lo, b_hi, flux):
    """Q_ij = 2 lambda sqrt(A_co) (T_s,j - T_s,i) into i over every touching pair,
    A_co = pi a^2 of the geometric overlap circle; q gains it for owned particles
    (pairwise: what one loses the other gains; a pair with a ghost is evaluated
    alike on both ranks). flux += sum w Q_ij r_ij, w the fraction of the branch
    from j to i inside region B (b_lo <= y < b_hi), halved for a ghost partner:
    the volume average of the conductive flux over region B."""
    n = nbr_start.shape[0] - 1
    total = 0.0
    for i in range(n):
        for k in range(nbr_start[i], nbr_start[i + 1]):
            j = nbr_j[k]
            code = nbr_image[k]
            dx = x[i, 0] - x[j, 0] - shift_table[code, 0]
            dy = x[i, 1] - x[j, 1] - shift_table[code, 1]
            dz = x[i, 2] - x[j, 2] - shift_table[code, 2]
            d2 = dx * dx + dy * dy + dz * dz
            r1 = min(radius[i], radius[j])
            r2 = max(radius[i], radius[j])
            if d2 >= (r1 + r2) ** 2:
                continue
            dist = math.sqrt(d2)
            # overlap circle, symmetric in the pair: a^2 = prod / (4 d^2)
            prod = (dist + r1 + r2) * (dist + r2 - r1) * (dist - r2 + r1) * (r1 + r2 - dist)
            if dist <= r2 - r1 or prod <= 0.0:
                a = r1           # one sphere inside the other: the smaller cross-section
            else:
                a = math.sqrt(prod) / (2.0 * dist)
            g = 2.0 * lam * math.sqrt(math.pi) * a
            heat = g * (T_surface[j] - T_surface[i])
            owned = add_pair_heat(q, conductance, i, j, n_owned, heat, g)
            w = branch_share_in_region(x[i, 1], dy, height, b_lo, b_hi) * (1.0 if owned else 0.5)
            flux[0] += w * heat * dx
            flux[1] += w * heat * dy
            flux[2] += w * heat * dz
            total += abs(heat)
    return total


@kernel
def wall_heat(x, radius, n_owned, height, lam, T_bottom, T_top, T_surface, q, conductance):
    """Contact conduction with the walls y = 0 (T_bottom) and y = H (T_top);
    returns the heat the walls gave the particles [W]."""
    total = 0.0
    for i in range(n_owned):
        R = radius[i]
        for w in range(2):
            gap = x[i, 1] if w == 0 else height - x[i, 1]
            if gap >= R:
                continue
            a = math.sqrt(max(R * R - gap * gap, 0.0))
            wall_t = T_bottom if w == 0 else T_top
            g = 2.0 * lam * math.sqrt(math.pi) * a
            heat = g * (wall_t - T_surface[i])
            q[i] += heat
            conductance[i] += g
            total += heat
    return total


@kernel
def largest_ratio(a, b):
    worst = 0.0
    for i in range(a.shape[0]):
        r = a[i] / b[i]
        if r > worst:
            worst = r
    return worst
