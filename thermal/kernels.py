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

from pdem.jit import as_index, inline, kernel


SURFACE_COLUMNS = 7     # per class: g, G_s, dT_s/dq_ext, g/(g+alpha), 1/(g+alpha), A, alpha


@kernel
def shell_factors(n_owned, shells, radius, rho_c, lam, alpha, dt):
    """The elimination of every particle's tridiagonal system (radial model), which
    changes only with the layout (and with alpha under Gunn's correlation), so a step
    is two short recurrences per particle. Per shell k: the capacity rate
    C_k = rho c V_k / dt, the forward multiplier w_k, 1/B'_k of the eliminated diagonal
    and the back-substitution coupling R face_k+1 / B'_k; per particle (SURFACE_COLUMNS)
    g = 2 lambda/dr, G_s = A g alpha / (g + alpha), dT_s/dq_ext (the response), and the
    surface node's constants g/(g+alpha), 1/(g+alpha), A and alpha, so that a step
    divides nothing. Returns (n, shells, 4), (n, SURFACE_COLUMNS)."""
    vol = np.empty(shells)
    face = np.empty(shells + 1)
    for k in range(shells):
        vol[k] = (4.0 / 3.0) * math.pi * ((k + 1.0) ** 3 - k ** 3) / shells ** 3
    for k in range(shells + 1):
        face[k] = 4.0 * math.pi * lam * k * k / shells     # conductance between shells k-1 and k, / R
    face[shells] = 0.0
    factors = np.empty((n_owned, shells, 4))
    surface = np.empty((n_owned, SURFACE_COLUMNS))
    for i in range(n_owned):
        R = radius[i]
        g = 2.0 * lam * shells / R
        area = 4.0 * math.pi * R * R
        G_s = area * g * alpha[i] / (g + alpha[i])
        b_prev = 1.0
        for k in range(shells):
            cap = rho_c[i] * R ** 3 / dt * vol[k]
            b = cap + R * (face[k] + face[k + 1])
            if k == shells - 1:
                b += G_s
            w = 0.0
            if k > 0:              # off-diagonals -R face[k]
                off = R * face[k]
                w = off / b_prev
                b -= w * off
            factors[i, k, 0] = cap
            factors[i, k, 1] = w
            factors[i, k, 2] = 1.0 / b
            factors[i, k, 3] = R * face[k + 1] / b
            b_prev = b
        share = g / (g + alpha[i])
        surface[i, 0] = g
        surface[i, 1] = G_s
        # a unit q_ext enters only the last row, which no elimination step scales
        surface[i, 2] = (g * share / b_prev + 1.0 / area) / (g + alpha[i])
        surface[i, 3] = share
        surface[i, 4] = 1.0 / (g + alpha[i])
        surface[i, 5] = area
        surface[i, 6] = alpha[i]
    return factors, surface


@kernel
def lumped_factors(n_owned, radius, rho_c, alpha, dt):
    """The lumped model's constants per particle (or class) as a table of
    SURFACE_COLUMNS columns (the type of shell_factors' surface table, so both models
    pass the same arrays), of which three are used: C / dt (C = rho c V), alpha A, and
    1 / (C / dt + alpha A), the response dT/dq_ext of a backward Euler step."""
    surface = np.zeros((n_owned, SURFACE_COLUMNS))
    for i in range(n_owned):
        R = radius[i]
        cap = rho_c[i] * (4.0 / 3.0) * math.pi * R * R * R / dt
        h_area = alpha[i] * 4.0 * math.pi * R * R
        surface[i, 0] = cap
        surface[i, 1] = h_area
        surface[i, 2] = 1.0 / (cap + h_area)
    return surface



SHELL_BLOCK = 256      # particles per block of advance_shells: a block's shells (20 kB) stay in the first cache level


@kernel
def advance_shells(T, n_owned, T_f, q_ext, factors, surface_factors, factor_class,
                   T_surface, response, conductance, inverse_surface_conductance, inverse_capacity, limits, consume):
    """One implicit (backward Euler) step of every owned particle's shells, in place.
    T is shells-major (shells x n: one shell's temperatures of consecutive particles
    are contiguous), so the recurrences over the shells run across particles in SIMD
    lanes. q_ext: heat arriving at each surface [W]; factors, surface_factors:
    shell_factors (lumped: lumped_factors) of the particles' classes, particle i's being
    factor_class[i] (empty: row i): particles of one size, density and alpha share
    them, so a monodisperse bed reads one table instead of 400 bytes per particle and
    step. Fills T_surface and, if `response` has n_owned entries, dT_surface/dq_ext
    [K/W] (the step is linear in q_ext). If `limits` has two entries, they receive
    coupling_ratios(conductance, inverse_surface_conductance, inverse_capacity) of the
    same particles (one call instead of two). consume: leaves q_ext and conductance zero
    behind it, block by block while they are in cache (the buffers the next force pass
    adds to: no pass of their own to clear them). Returns the heat to the fluid [W], at
    the new time, summed per block (finiteness is checked outside: fastmath may assume
    it here)."""
    shells = T.shape[0]
    if shells == 1:       # lumped: uniform temperature, lumped_factors per class, the ratios in its loop
        return advance_lumped(T, n_owned, T_f, q_ext, surface_factors, factor_class, T_surface, response,
                              conductance, inverse_capacity, limits, consume, np.zeros(0, dtype=np.uint8),
                              np.zeros(0, dtype=np.int64), np.zeros((0, 3)), 1.0, 0.0, 0.0, 0.0)[0]
    want_response = response.shape[0] == n_owned
    if limits.shape[0] == 2:
        limits[0], limits[1] = coupling_ratios(conductance[:n_owned], inverse_surface_conductance,
                                               inverse_capacity)
    last = shells - 1
    transfer = np.empty(SHELL_BLOCK)           # per block: only their sum is wanted
    total = 0.0
    if factor_class.shape[0] != n_owned:
        # no classes (every particle its own factor rows): particle by particle, each
        # reading its 40 contiguous factors (gathering them per lane was 5-10 % slower)
        line = np.empty(shells)
        for first in range(0, n_owned, SHELL_BLOCK):
            count = min(SHELL_BLOCK, n_owned - first)
            for p in range(count):
                i = first + p
                d = 0.0
                for k in range(last):                       # forward elimination
                    d = factors[i, k, 0] * T[k, i] + factors[i, k, 1] * d
                    line[k] = d
                t = (factors[i, last, 0] * T[last, i] + surface_factors[i, 1] * T_f + surface_factors[i, 3] * q_ext[i]
                     + factors[i, last, 1] * d) * factors[i, last, 2]
                T[last, i] = t
                for k in range(last - 1, -1, -1):           # back substitution
                    t = line[k] * factors[i, k, 2] + factors[i, k, 3] * t
                    T[k, i] = t
                g, inverse = surface_factors[i, 0], surface_factors[i, 4]
                area, h = surface_factors[i, 5], surface_factors[i, 6]
                t_s = (g * T[last, i] + h * T_f + q_ext[i] / area) * inverse
                T_surface[i] = t_s
                transfer[p] = h * area * (t_s - T_f)
                if want_response:
                    response[i] = surface_factors[i, 2]
            total += lane_sum(transfer, count)
            if consume:
                clear_block(q_ext, conductance, first, count)
        return total
    # a block whose particles share one class (equal size, density, alpha) reads each
    # shell's factors as scalars; other blocks read their classes' per lane (a gather)
    scratch = np.empty((shells, SHELL_BLOCK))
    lanes = np.empty(SHELL_BLOCK, dtype=np.uint64)      # unsigned: gathered without a wrap-around test
    for first in range(0, n_owned, SHELL_BLOCK):
        count = min(SHELL_BLOCK, n_owned - first)
        stop = first + count
        c = as_index(factor_class[first])
        shared = True
        for p in range(count):
            lanes[p] = as_index(factor_class[first + p])
            shared = shared and lanes[p] == c
        q = q_ext[first:stop]
        if shared:
            g, G_s, share = surface_factors[c, 0], surface_factors[c, 1], surface_factors[c, 3]
            source = G_s * T_f
            row, s0 = T[0, first:stop], scratch[0]
            f0 = factors[c, 0, 0]
            for p in range(count):
                s0[p] = f0 * row[p]
            for k in range(1, last):                    # forward elimination
                f0, f1 = factors[c, k, 0], factors[c, k, 1]
                row, sk, sp = T[k, first:stop], scratch[k], scratch[k - 1]
                for p in range(count):
                    sk[p] = f0 * row[p] + f1 * sp[p]
            f0, f1, f2 = factors[c, last, 0], factors[c, last, 1], factors[c, last, 2]
            row, sp = T[last, first:stop], scratch[last - 1]
            for p in range(count):
                row[p] = (f0 * row[p] + source + share * q[p] + f1 * sp[p]) * f2
            for k in range(last - 1, -1, -1):           # back substitution
                f2, f3 = factors[c, k, 2], factors[c, k, 3]
                row, up, sk = T[k, first:stop], T[k + 1, first:stop], scratch[k]
                for p in range(count):
                    row[p] = sk[p] * f2 + f3 * up[p]
        else:
            row, s0 = T[0, first:stop], scratch[0]
            for p in range(count):
                s0[p] = factors[lanes[p], 0, 0] * row[p]
            for k in range(1, last):
                row, sk, sp = T[k, first:stop], scratch[k], scratch[k - 1]
                for p in range(count):
                    sk[p] = factors[lanes[p], k, 0] * row[p] + factors[lanes[p], k, 1] * sp[p]
            row, sp = T[last, first:stop], scratch[last - 1]
            for p in range(count):
                cp = lanes[p]
                row[p] = (factors[cp, last, 0] * row[p] + surface_factors[cp, 1] * T_f
                          + surface_factors[cp, 3] * q[p] + factors[cp, last, 1] * sp[p]) * factors[cp, last, 2]
            for k in range(last - 1, -1, -1):
                row, up, sk = T[k, first:stop], T[k + 1, first:stop], scratch[k]
                for p in range(count):
                    row[p] = sk[p] * factors[lanes[p], k, 2] + factors[lanes[p], k, 3] * up[p]
        # the surface node (no capacity) from the last shell, the fluid and the heat arriving
        row = T[last, first:stop]
        for p in range(count):
            cp = c if shared else lanes[p]
            g, inverse, area, h = (surface_factors[cp, 0], surface_factors[cp, 4], surface_factors[cp, 5],
                                   surface_factors[cp, 6])
            t_s = (g * row[p] + h * T_f + q[p] / area) * inverse
            T_surface[first + p] = t_s
            transfer[p] = h * area * (t_s - T_f)
            if want_response:
                response[first + p] = surface_factors[cp, 2]
        total += lane_sum(transfer, count)
        if consume:
            clear_block(q_ext, conductance, first, count)
    return total


@inline
def clear_block(q_ext, conductance, first, count):
    """Zeroes the heat and conductances of a block the step has used (over slices: the
    loop indexed from `first` was not vectorised and took 12 of the lumped step's 40 us)."""
    heat, exchange = q_ext[first:first + count], conductance[first:first + count]
    for p in range(count):
        heat[p] = 0.0
        exchange[p] = 0.0


HELD_BOTTOM, HELD_TOP = 1, 2      # hold_codes: a particle held at T_bottom, at T_top (0: free)


@kernel
def advance_lumped(T, n_owned, T_f, q_ext, lumped, factor_class, T_surface, response, conductance,
                   inverse_capacity, limits, consume, codes, band, x, height, thickness, T_bottom, T_top):
    """advance_shells of the lumped model: T_new = (C/dt T + q_ext + alpha A T_f) /
    (C/dt + alpha A) per particle, `lumped` from lumped_factors, per class (one class:
    scalars, the loop reads nothing per particle but T, q_ext and G) or per particle;
    limits (two entries: else skipped) receive coupling_ratios' two ratios (no surface
    node: the first is 0) from the same loop, and consume is as in advance_shells. Blocks
    over slices of the arrays (the ratios' pass, the clearing and the update as passes of
    their own cost 2.5x, and the indexed loops were not vectorised).
    codes, band, x, ... T_top: the held regions (hold_codes; no codes: none held), the
    codes of the `band` rows first set from their centres, then in the update a held
    particle takes its region's temperature by a select (the held rows as an indexed
    pass of gathers were a third of the step: 11 of 30 us for 1,607 of 10,976 rows).
    Returns the heat to the fluid [W] and C/dt times what the held ones were raised
    [W] (times dt: the energy they took), each summed per block; the heat to the fluid
    of a held particle is that of its free value, the one its energy balance used."""
    want_response = response.shape[0] == n_owned
    want_limits = limits.shape[0] == 2
    one = lumped.shape[0] == 1
    classes = factor_class.shape[0] == n_owned
    held = codes.shape[0] == n_owned
    cap, h_area, inverse = lumped[0, 0], lumped[0, 1], lumped[0, 2]
    inverse_one = inverse_capacity.shape[0] == 1
    # the thermal step of one class: the update, the maxima of G and the clearing in one
    # loop per block, loops of their own (as three loops the step took 1.05-1.1x as long;
    # the fused lines as a branch inside the loops below, 1.14-1.28x)
    fused = one and want_limits and inverse_one and consume and not want_response
    transfer = np.empty(SHELL_BLOCK)
    gain = np.zeros(SHELL_BLOCK)
    largest = np.zeros(SHELL_BLOCK)     # running maxima per lane (a maximum is exact in any order)
    source = h_area * T_f
    total = 0.0
    added = 0.0
    if held:
        set_hold_codes(codes, band, x, height, thickness)
    for first in range(0, n_owned, SHELL_BLOCK):
        count = min(SHELL_BLOCK, n_owned - first)
        stop = first + count
        temperature, heat, surface = T[0, first:stop], q_ext[first:stop], T_surface[first:stop]
        exchange = conductance[first:stop]
        if fused and held:
            code = codes[first:stop]
            for p in range(count):
                t_free = (cap * temperature[p] + heat[p] + source) * inverse
                target = T_bottom if code[p] == HELD_BOTTOM else T_top
                t_new = t_free if code[p] == 0 else target
                temperature[p] = t_new
                surface[p] = t_new
                transfer[p] = h_area * (t_free - T_f)
                gain[p] = cap * (t_new - t_free)
                largest[p] = max(largest[p], exchange[p])
                heat[p] = 0.0
                exchange[p] = 0.0
            total += lane_sum(transfer, count)
            added += lane_sum(gain, count)
            continue
        if fused:
            for p in range(count):
                t_new = (cap * temperature[p] + heat[p] + source) * inverse
                temperature[p] = t_new
                surface[p] = t_new
                transfer[p] = h_area * (t_new - T_f)
                largest[p] = max(largest[p], exchange[p])
                heat[p] = 0.0
                exchange[p] = 0.0
            total += lane_sum(transfer, count)
            continue
        if one and held:
            code = codes[first:stop]
            for p in range(count):
                t_free = (cap * temperature[p] + heat[p] + source) * inverse
                target = T_bottom if code[p] == HELD_BOTTOM else T_top
                t_new = t_free if code[p] == 0 else target
                temperature[p] = t_new
                surface[p] = t_new
                transfer[p] = h_area * (t_free - T_f)
                gain[p] = cap * (t_new - t_free)
        elif one:
            for p in range(count):
                t_new = (cap * temperature[p] + heat[p] + source) * inverse
                temperature[p] = t_new
                surface[p] = t_new
                transfer[p] = h_area * (t_new - T_f)
        else:
            for p in range(count):
                i = first + p
                c = as_index(factor_class[i] if classes else i)
                t_free = (lumped[c, 0] * temperature[p] + heat[p] + lumped[c, 1] * T_f) * lumped[c, 2]
                t_new = t_free
                if held and codes[i] != 0:
                    t_new = T_bottom if codes[i] == HELD_BOTTOM else T_top
                temperature[p] = t_new
                surface[p] = t_new
                transfer[p] = lumped[c, 1] * (t_free - T_f)
                gain[p] = lumped[c, 0] * (t_new - t_free)
        if want_limits:
            if inverse_one:         # one class: the largest G, times its inverse at the end
                for p in range(count):
                    largest[p] = max(largest[p], exchange[p])
            else:
                for p in range(count):
                    largest[p] = max(largest[p], exchange[p] * inverse_capacity[first + p])
        if want_response:
            for p in range(count):
                i = first + p
                response[i] = inverse if one else lumped[factor_class[i] if classes else i, 2]
        total += lane_sum(transfer, count)
        if held:
            added += lane_sum(gain, count)
        if consume:
            clear_block(q_ext, conductance, first, count)
    if want_limits:
        limits[0] = 0.0
        limits[1] = largest.max() * (inverse_capacity[0] if inverse_one else 1.0)
    return total, added


@inline
def _held_code(y, height, thickness):
    """HELD_BOTTOM, HELD_TOP or 0 for a centre at y (periodic in y)."""
    y = y - height * math.floor(y * (1.0 / height))
    return HELD_BOTTOM if y < thickness else (HELD_TOP if y >= height - thickness else 0)


@kernel
def set_hold_codes(codes, band, x, height, thickness):
    """The held-region codes of the `band` rows from their centres now."""
    for k in range(band.shape[0]):
        i = band[k]
        codes[i] = _held_code(x[i, 1], height, thickness)


@kernel
def hold_codes(x, rows, n_owned, height, thickness, slack):
    """advance_lumped's held regions for a layout: the code of every owned particle
    (HELD_BOTTOM, HELD_TOP, 0) from its centre, and the band: the rows of `rows`
    (rows_near_regions) within `slack` of a region's edge or of the periodic face
    y = 0 = H, whose code a move of less than `slack` can change (their codes are set
    again at every step; the others hold until the next layout)."""
    codes = np.zeros(n_owned, dtype=np.uint8)
    band = np.empty(rows.shape[0], dtype=np.int64)
    count = 0
    for k in range(rows.shape[0]):
        i = rows[k]
        y = x[i, 1] - height * math.floor(x[i, 1] * (1.0 / height))
        codes[i] = _held_code(x[i, 1], height, thickness)
        edge = min(abs(y - thickness), abs(y - (height - thickness)), y, height - y)
        band[count] = i
        count += edge < slack
    return codes, band[:count]


@kernel
def shell_energy(T, n_owned, radius, rho_c):
    """Thermal energy sum rho c_p V_k T_k of the owned particles [J] (T shells-major)."""
    shells = T.shape[0]
    total = 0.0
    for i in range(n_owned):
        dr = radius[i] / shells
        for k in range(shells):
            total += rho_c[i] * (4.0 / 3.0) * math.pi * dr ** 3 * ((k + 1.0) ** 3 - k ** 3) * T[k, i]
    return total


@kernel
def volume_mean(T, n_owned):
    """Volume-averaged temperature of each owned particle (equal-thickness shells; T
    shells-major)."""
    shells = T.shape[0]
    out = np.zeros(n_owned)
    for k in range(shells):        # the sum per particle in shell order, as row by row
        weight = (k + 1.0) ** 3 - k ** 3
        for i in range(n_owned):
            out[i] += weight * T[k, i]
    for i in range(n_owned):
        out[i] = out[i] / shells ** 3
    return out


@kernel
def rows_near_regions(x, n_owned, height, reach):
    """The owned rows whose centre lies within `reach` of y = 0 or y = H (periodic in
    y): the only ones that can be in a held region until the next rebuild, when reach
    exceeds the region's thickness by the skin (no centre moves half a skin in y
    between rebuilds: the flow streams along x)."""
    out = np.empty(n_owned, dtype=np.int64)
    count = 0
    per_height = 1.0 / height
    for i in range(n_owned):
        y = x[i, 1] - height * math.floor(x[i, 1] * per_height)
        out[count] = i
        count += (y < reach) | (y >= height - reach)
    return out[:count]


@kernel
def hold_regions(T, rows, x, radius, rho_c, height, thickness, T_bottom, T_top, T_surface):
    """Particles (of `rows`, see rows_near_regions) whose centre lies within `thickness`
    of y = 0 or y = H are held at T_bottom or T_top in every shell (T shells-major);
    returns the energy that took [J]. (The lumped model holds inside its update:
    advance_lumped, hold_codes.)"""
    shells = T.shape[0]
    volume = np.empty(shells)                 # shell volumes in units of (R / shells)^3 4 pi / 3
    for k in range(shells):
        volume[k] = (k + 1.0) ** 3 - k ** 3
    added = 0.0
    for row in range(rows.shape[0]):
        i = rows[row]
        code = _held_code(x[i, 1], height, thickness)
        if code == 0:
            continue
        target = T_bottom if code == HELD_BOTTOM else T_top
        change = 0.0
        for k in range(shells):
            change += volume[k] * (target - T[k, i])
            T[k, i] = target
        added += rho_c[i] * (4.0 / 3.0) * math.pi * (radius[i] / shells) ** 3 * change
        T_surface[i] = target
    return added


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


@inline
def contact_conductance_at(d2, inverse_d2, r_i, r_j, lam):
    """G = 2 lambda sqrt(A_co) of a touching pair (d2 < (r_i + r_j)^2), A_co = pi a^2 of
    the geometric overlap circle: Q_ij = G (T_s,j - T_s,i) flows into i. From the squared
    centre distance (and its inverse, which the force pass has from 1/d) alone, so the
    force pass can call it where the pair geometry already is (pdem/contacts.py):
    a^2 = ((r_i + r_j)^2 - d^2)(d^2 - (r_i - r_j)^2) / (4 d^2); one sphere inside the
    other conducts through the smaller cross-section."""
    outer = (r_i + r_j) * (r_i + r_j) - d2
    inner = d2 - (r_i - r_j) * (r_i - r_j)
    if inner <= 0.0:
        a2 = min(r_i, r_j) ** 2
    else:
        a2 = 0.25 * outer * inner * inverse_d2
    return 2.0 * lam * math.sqrt(math.pi * a2)


@inline
def contact_conductance(d2, r_i, r_j, lam):
    """contact_conductance_at of the squared centre distance alone."""
    return contact_conductance_at(d2, 1.0 / d2, r_i, r_j, lam)


@inline
def region_weight(y, dy, height, b_lo, b_hi):
    """branch_share_in_region with the common case first: both ends of the branch
    inside region B of the primary image."""
    y_i = y - height * math.floor(y / height)
    if b_lo <= y_i < b_hi and b_lo <= y_i - dy < b_hi:
        return 1.0
    return branch_share_in_region(y, dy, height, b_lo, b_hi)


@kernel
def contact_heat(x, radius, n_owned, nbr_start, nbr_j, nbr_image, shift_table, T_surface, lam, q,
                 conductance, height, b_lo, b_hi, flux):
    """The contact conduction of pdem.contacts.pair_forces(with_heat=True) on its own
    walk of the list: for a thermal step that no force pass prepared (a model driven
    by hand), and the reference the fused pass is tested against."""
    n = nbr_start.shape[0] - 1
    for i in range(n):
        for k in range(nbr_start[i], nbr_start[i + 1]):
            j = nbr_j[k]
            code = nbr_image[k]
            dx = x[i, 0] - x[j, 0] - shift_table[code, 0]
            dy = x[i, 1] - x[j, 1] - shift_table[code, 1]
            dz = x[i, 2] - x[j, 2] - shift_table[code, 2]
            d2 = dx * dx + dy * dy + dz * dz
            if d2 >= (radius[i] + radius[j]) ** 2:
                continue
            g = contact_conductance(d2, radius[i], radius[j], lam)
            heat = g * (T_surface[j] - T_surface[i])
            q[i] += heat
            conductance[i] += g
            owned = j < n_owned
            if owned:
                q[j] -= heat
                conductance[j] += g
            w = region_weight(x[i, 1], dy, height, b_lo, b_hi) * (1.0 if owned else 0.5) * heat
            flux[0] += w * dx
            flux[1] += w * dy
            flux[2] += w * dz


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


@inline
def lane_sum(values, n):
    """Sum of values[:n] as eight interleaved partial sums added in a fixed order: the
    same result every run (no reassociation), without one add latency per element."""
    s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
    whole = n - n % 8
    for i in range(0, whole, 8):
        s0 += values[i]
        s1 += values[i + 1]
        s2 += values[i + 2]
        s3 += values[i + 3]
        s4 += values[i + 4]
        s5 += values[i + 5]
        s6 += values[i + 6]
        s7 += values[i + 7]
    for i in range(whole, n):
        s0 += values[i]
    return ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))


@kernel
def coupling_ratios(conductance, inverse_surface_conductance, inverse_capacity):
    """Largest G / (A g) of the surface node (empty inverse_surface_conductance: no
    shells) and largest G / C of the surface shell over the particles, in one pass
    (the inverses are kept per layout: products, not divisions, every step; one value
    of each for particles of one class: the largest G times it). Eight running maxima
    (a maximum is exact in any order): no chain of compares one after the other."""
    n = conductance.shape[0]
    with_shells = inverse_surface_conductance.shape[0] > 0
    one = inverse_capacity.shape[0] == 1
    thin = np.zeros(8)
    worst = np.zeros(8)
    whole = n - n % 8
    for first in range(0, whole, 8):
        for lane in range(8):
            i = first + lane
            if one:
                worst[lane] = max(worst[lane], conductance[i])
            else:
                if with_shells:
                    thin[lane] = max(thin[lane], conductance[i] * inverse_surface_conductance[i])
                worst[lane] = max(worst[lane], conductance[i] * inverse_capacity[i])
    for i in range(whole, n):
        if one:
            worst[0] = max(worst[0], conductance[i])
        else:
            if with_shells:
                thin[0] = max(thin[0], conductance[i] * inverse_surface_conductance[i])
            worst[0] = max(worst[0], conductance[i] * inverse_capacity[i])
    if one:             # the inverses are positive: the largest product is that of the largest G
        largest = worst.max()
        return (largest * inverse_surface_conductance[0] if with_shells else 0.0), largest * inverse_capacity[0]
    return thin.max(), worst.max()
