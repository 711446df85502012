"""Particle-particle view factors by the corrected solid angle with nearest-first
shadowing (dissertation 5.10-5.26).

For particle i and a neighbour j at centre distance D, sin phi = r_j / D and the
corrected half-angle is phi* = phi + a exp(b S), S = (D - r_i - r_j) / r_j (5.21-5.24).
The unshadowed view factor is the cap fraction (1 - cos phi*) / 2, taken
analytically (within 1.2 % of the exact two-sphere value for S <= 6). The N_p
surface points of i (equal-area rings, 5.10-5.20) only apportion what nearer
neighbours hide: of the points inside j's cap, the fraction not already marked by
a nearer neighbour scales the cap fraction. Marking by points alone would err by
up to +-45 % at N_p = 400 depending on how the pair sits against the point rings.
"""
import math
import time

import numpy as np
import scipy.sparse

from pdem.jit import LINE_WORDS, claim_bits, inline, kernel, popcount, prefetch_item
from pdem.neighbours import Frame, NeighbourList

from .exact import EQUAL_COLUMN, tabulated_view_factor_equal, tabulated_view_factor_u, table as exact_table

CORRECTION_A = 0.03407
CORRECTION_B = -1.965


def equal_area_points(count):
    """Unit vectors of N_p equal-area points on a sphere (5.10-5.20, radius 1)."""
    area = 4.0 * math.pi / count
    d_equal = math.sqrt(area)
    m_theta = max(1, int(round(math.pi / d_equal)))
    d_theta = math.pi / m_theta
    d_phi = area / d_theta
    points = []
    for m in range(m_theta):
        theta = math.pi * (m + 0.5) / m_theta
        m_phi = max(1, int(round(2.0 * math.pi * math.sin(theta) / d_phi)))
        for k in range(m_phi):
            phi = 2.0 * math.pi * k / m_phi
            points.append((math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta)))
    return np.array(points)


@kernel
def cap_fraction(distance, r_i, r_j):
    """(1 - cos phi*) / 2 of the corrected solid angle of j seen from i's centre, and
    phi* itself."""
    s = (distance - r_i - r_j) / r_j
    phi = math.asin(min(1.0, r_j / distance)) if distance > r_j else 0.5 * math.pi
    phi_star = min(phi + CORRECTION_A * math.exp(CORRECTION_B * s), 0.5 * math.pi)
    return 0.5 * (1.0 - math.cos(phi_star)), phi_star


@inline
def unshadowed_factor(distance, r_i, r_j, u, exact, table):
    """The pair factor F_ij before shadowing: the exact two-sphere value from `table`
    (u = ln(r_j / r_i)) or the dissertation's fit (5.21-5.24)."""
    if exact:
        return tabulated_view_factor_u(distance, r_i, r_j, u, table)
    return cap_fraction(distance, r_i, r_j)[0]


def point_rings(points):
    """Ring layout of equal-area points (rings of one polar angle, the k-th point of
    a ring of m at azimuth 2 pi k / m): ring starts and (polar angle, its cosine, its
    sine) per ring, so a cap only visits the rings and azimuths it can reach."""
    z = points[:, 2]
    starts = np.concatenate(([0], np.nonzero(np.diff(z) != 0.0)[0] + 1, [len(z)])).astype(np.int64)
    theta = np.arccos(np.clip(z[starts[:-1]], -1.0, 1.0))
    assert np.all(np.diff(theta) > 0)
    return starts, np.stack([theta, np.cos(theta), np.sin(theta)], axis=1)


# Caps as bitmasks (N_p <= MASK_POINTS): the directions are binned on a cube map of
# CUBE x CUBE cells per face (odd, so the face centres, the walls' directions, are cell
# centres) and the half-angles in LEVELS steps of (pi/2)/LEVELS; for every cell and
# level the bits of the points inside that cap about the cell's centre are stored, so
# testing and marking a cap is an AND and a popcount per 64 points. A cap's direction
# moves by at most half a cell (~1 deg) and its half-angle by half a level (~1 deg):
# well inside the point spacing (10 deg at N_p = 400). Unshadowed caps are unaffected
# (all their points are free, so the share is 1 whatever the mask holds). A cap narrower
# than the point spacing holds the point nearest its cell's centre, which decides it.
CUBE, LEVELS, MASK_POINTS = 31, 48, 640
CELLS = 6 * CUBE * CUBE     # directions on the cube map
MASK_AHEAD = 6     # neighbours ahead whose mask read starts early (each read misses in the table; 4: 0.98)


@kernel
def cube_cell(ux, uy, uz):
    """The cell of direction u (of any length) on the cube map (faces +x, -x, +y, -y,
    +z, -z). Its face by arithmetic on 0/1 weights, not by selects: which axis is largest
    is a coin toss from one neighbour to the next, and LLVM made the selects branches
    (the walk's keys 0.86 paired, the same cells)."""
    ax, ay, az = abs(ux), abs(uy), abs(uz)
    on_x = 1.0 if (ax >= ay) & (ax >= az) else 0.0
    on_z = 1.0 if (az > ax) & (az > ay) else 0.0
    on_y = 1.0 - on_x - on_z
    major = max(ax, max(ay, az))
    signed = on_x * ux + on_y * uy + on_z * uz
    face = int(2.0 * on_y + 4.0 * on_z) + int(signed <= 0.0)
    a = (on_x * uy + (1.0 - on_x) * ux) / major        # products by 0 and 1: exactly the chosen component
    b = (on_z * uy + (1.0 - on_z) * uz) / major
    ia = min(CUBE - 1, max(0, int((a + 1.0) * 0.5 * CUBE)))
    ib = min(CUBE - 1, max(0, int((b + 1.0) * 0.5 * CUBE)))
    return (face * CUBE + ia) * CUBE + ib


@kernel
def cap_masks(points):
    """The cap masks as rows of a table ((LEVELS + 1) * CELLS, width) uint64, the cap of
    cell `cell` and level `level` in row mask_key's level * CELLS + cell;
    the last word of a row is its count of points, so a test reads one 64-byte line
    (the table is 18 MB and each neighbour's lookup is a miss). Up to 7 words (N_p <=
    448) the rows are padded to LINE_WORDS: claim_bits takes the whole line at once."""
    n = points.shape[0]
    words = (n + 63) // 64
    width = LINE_WORDS if words < LINE_WORDS else words + 1
    cells = CELLS
    masks = np.zeros((cells, LEVELS + 1, width), dtype=np.uint64)
    counts = np.zeros((cells, LEVELS + 1), dtype=np.int64)
    nearest = np.zeros(cells, dtype=np.int64)
    cosines = np.empty(LEVELS + 1)
    for level in range(LEVELS + 1):
        cosines[level] = math.cos(level * 0.5 * math.pi / LEVELS)
    cosines[LEVELS] = 0.0                      # the hemisphere exactly (a wall)
    for face in range(6):
        for ia in range(CUBE):
            for ib in range(CUBE):
                a = (ia + 0.5) / CUBE * 2.0 - 1.0
                b = (ib + 0.5) / CUBE * 2.0 - 1.0
                if face < 2:
                    cx, cy, cz = (1.0 if face == 0 else -1.0), a, b
                elif face < 4:
                    cx, cy, cz = a, (1.0 if face == 2 else -1.0), b
                else:
                    cx, cy, cz = a, b, (1.0 if face == 4 else -1.0)
                norm = math.sqrt(cx * cx + cy * cy + cz * cz)
                cx, cy, cz = cx / norm, cy / norm, cz / norm
                cell = (face * CUBE + ia) * CUBE + ib
                best = -2.0
                for p in range(n):
                    dot = points[p, 0] * cx + points[p, 1] * cy + points[p, 2] * cz
                    if dot > best:
                        best, nearest[cell] = dot, p
                    for level in range(1, LEVELS + 1):
                        if dot > cosines[level]:
                            masks[cell, level, p >> 6] |= np.uint64(1) << np.uint64(p & 63)
                            counts[cell, level] += 1
    for cell in range(cells):
        for level in range(LEVELS + 1):
            if counts[cell, level] == 0:       # narrower than the point spacing: its nearest point decides
                p = nearest[cell]
                masks[cell, level, p >> 6] |= np.uint64(1) << np.uint64(p & 63)
                counts[cell, level] = 1
            masks[cell, level, width - 1] = np.uint64(counts[cell, level])
    # level-major: the few levels of the far neighbours (most of a row: levels 5-8 hold 78 %
    # of the pairs within 3 d at phi 0.55) lie together, 1.5 MB of the table (0.965 paired)
    return np.ascontiguousarray(masks.transpose(1, 0, 2)).reshape(((LEVELS + 1) * cells, width))


@inline
def mask_level(cos_star):
    """The half-angle step of a cap of cos(half-angle) cos_star in the mask table."""
    return min(LEVELS, int(_rough_acos(cos_star) / (0.5 * math.pi / LEVELS) + 0.5))


@inline
def mask_key(ux, uy, uz, cos_star):
    """The row of cap_masks' table that holds the cap about direction u of cos(half-angle)
    cos_star."""
    return mask_level(cos_star) * CELLS + cube_cell(ux, uy, uz)


@inline
def masked_share(masks, free_bits, key):
    """visible_share by the cap masks, of the cap in row `key` of the table: (share of the
    cap's points still free, points newly taken); the free bits of the points inside are
    cleared (free_bits: at least LINE_WORDS words, those past the points' zero). The
    planes' test; row_view_factors' walk has it written out: called per neighbour, numba
    kept a reference count on each array argument, an atomic add and subtract per call."""
    width = masks.shape[1]
    inside = int(masks[key, width - 1])           # the count, on the mask's own cache line
    if width == LINE_WORDS:
        free = claim_bits(masks, key, free_bits)
    else:
        free = 0
        for w in range(width - 1):   # no branch: whether a word holds free points inside is a coin toss
            hit = masks[key, w] & free_bits[w]
            free += popcount(hit)
            free_bits[w] ^= hit
    return free / inside, free


def _huge_page_copy(array):
    """A copy in 2 MB pages where the system grants them (Linux, transparent huge pages
    on madvise): the mask table is ~18 MB read at random, one read per neighbour, which in
    4 kB pages also misses the TLB (6 % of the update at N_p = 400)."""
    import mmap
    size = array.nbytes
    if not hasattr(mmap, "MADV_HUGEPAGE") or size < (2 << 20):
        return array
    buffer = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    buffer.madvise(mmap.MADV_HUGEPAGE)
    copy = np.frombuffer(buffer, dtype=array.dtype, count=array.size).reshape(array.shape)
    copy[...] = array
    return copy


def point_layout(points):
    """What row_view_factors needs besides the points: the ring layout (for the scan of
    large N_p) and the cap masks (N_p <= MASK_POINTS; empty beyond)."""
    ring_start, ring_theta = point_rings(points)
    if len(points) <= MASK_POINTS:
        masks = _huge_page_copy(cap_masks(points))
    else:
        masks = np.zeros((0, LINE_WORDS), dtype=np.uint64)
    return ring_start, ring_theta, masks


@inline
def _rough_acos(x):
    """acos within 7e-5 rad (Abramowitz & Stegun 4.4.45): good enough to choose which
    rings and azimuths to test, the exact dot product decides."""
    a = abs(x)
    r = math.sqrt(max(0.0, 1.0 - a)) * (1.5707288 + a * (-0.2121144 + a * (0.0742610 - 0.0187293 * a)))
    return r if x >= 0.0 else math.pi - r


@inline
def _take(p, taken, free):
    """Mark point p taken and drop it from the free list (free[0]: the live count,
    free[1:1+N]: the free points, free[1+N:]: each point's slot in that list)."""
    taken[p] = True
    count = free[0]
    n_points = taken.shape[0]
    slot = free[1 + n_points + p]
    moved = free[count]                 # the last free point takes p's slot
    free[slot] = moved
    free[1 + n_points + moved] = slot
    free[0] = count - 1


@inline
def _reset_free(taken, free):
    n_points = taken.shape[0]
    taken[:] = False
    free[0] = n_points
    for p in range(n_points):
        free[1 + p] = p
        free[1 + n_points + p] = 1 + p


@inline
def visible_share(points, ring_start, ring_theta, taken, free, margin, ux, uy, uz, cos_star):
    """Share of the points inside the cap (direction u, cosine of its half-angle
    cos_star) not taken by a nearer neighbour; marks them taken and returns (share,
    points newly taken). A cap narrower than the point spacing is decided by its
    nearest point. A cap with no free point within `margin` (more than the distance
    from any direction to its nearest point) is hidden whichever rule applies: once
    few points are free, that test over the free list spares the scan of the far,
    hidden neighbours. The scan visits only rings within the cap's polar reach and,
    in each, the azimuths within reach (one point of margin), testing each point by
    the same dot product as a scan of all points would."""
    half = _rough_acos(cos_star)
    if free[0] < 64:
        cos_wide = math.cos(min(half + margin, math.pi))
        hidden = True
        for s in range(1, free[0] + 1):
            p = free[s]
            if points[p, 0] * ux + points[p, 1] * uy + points[p, 2] * uz > cos_wide:
                hidden = False
                break
        if hidden:
            return 0.0, 0
    inside = 0
    marked = 0
    theta_u = _rough_acos(min(1.0, max(-1.0, uz)))
    phi_u = math.atan2(uy, ux)
    if phi_u < 0.0:            # in [0, 2 pi): every azimuth window below lies in [0, 2 count)
        phi_u += 2.0 * math.pi
    sin_u = math.sqrt(ux * ux + uy * uy)
    # rings by increasing polar angle: those within the cap's polar reach
    m_lo = np.searchsorted(ring_theta[:, 0], theta_u - half - 1e-4)
    m_hi = np.searchsorted(ring_theta[:, 0], theta_u + half + 1e-4)
    for m in range(m_lo, m_hi):
        first, count = ring_start[m], ring_start[m + 1] - ring_start[m]
        k_lo, k_hi = 0, count - 1
        across = ring_theta[m, 2] * sin_u
        if across > 1e-12:
            c = (cos_star - ring_theta[m, 1] * uz) / across
            if c < 1.0 + 1e-9 and c > -1.0:
                reach = _rough_acos(min(1.0, c)) + 1e-4
                step = 2.0 * math.pi / count
                lo = int(math.floor((phi_u - reach) / step)) - 1
                hi = int(math.ceil((phi_u + reach) / step)) + 1
                if hi - lo + 1 < count:
                    k_lo, k_hi = lo, hi
            elif c >= 1.0 + 1e-9:
                continue
        if k_lo < 0:           # azimuths wrap: shift the window into [0, 2 count)
            k_lo += count
            k_hi += count
        for kk in range(k_lo, k_hi + 1):
            p = first + (kk if kk < count else kk - count)
            dot = points[p, 0] * ux + points[p, 1] * uy + points[p, 2] * uz
            if dot > cos_star:
                inside += 1
                if not taken[p]:
                    marked += 1
                    _take(p, taken, free)
    if inside == 0:
        best, best_dot = 0, -2.0
        for p in range(points.shape[0]):
            dot = points[p, 0] * ux + points[p, 1] * uy + points[p, 2] * uz
            if dot > best_dot:
                best, best_dot = p, dot
        if taken[best]:
            return 0.0, 0
        _take(best, taken, free)
        return 1.0, 1
    return marked / inside, marked


@kernel
def transpose_pairs(n_owned, start, rows, cols, codes):
    """The half pairs p (rows i = rows[p], partners cols[p] = j at image codes[p], CSR by
    `start`) seen from their other end: transposed[bstart[j]:bstart[j+1]] are the pairs
    whose partner is owned j, each as (p, rows[p], 26 - codes[p], the image of i seen
    from j). With the half list this is every row's whole neighbourhood without
    duplicating it (the update's peak memory is its pair arrays); the row and the image
    beside the pair because read through p they were scattered reads (0.93 paired)."""
    bstart = np.zeros(n_owned + 1, dtype=np.int64)
    for p in range(start[n_owned]):
        if cols[p] < n_owned:
            bstart[cols[p] + 1] += 1
    for j in range(n_owned):
        bstart[j + 1] += bstart[j]
    fill = bstart[:-1].copy()
    transposed = np.empty((bstart[n_owned], 3), dtype=np.int32)
    for p in range(start[n_owned]):
        j = cols[p]
        if j < n_owned:
            transposed[fill[j], 0] = p
            transposed[fill[j], 1] = rows[p]
            transposed[fill[j], 2] = 26 - codes[p]
            fill[j] += 1
    return bstart, transposed


@inline
def order_by_gap(gaps, m, contact, order, fill, bucket):
    """order[:m] = the indices of gaps[:m] smallest first, ties by index: a counting
    sort into m buckets, then insertion sort (the nearly sorted array has few
    inversions). A third of np.argsort's time on rows of ~120 neighbours. contact: about
    the centre distance at a zero gap (r_i + r_j), which spreads the buckets; fill, bucket:
    scratch of m + 1 and m entries (two arrays: in one, LLVM had to keep the buckets'
    stores and the counts' in order, 1.04x as long)."""
    if m == 0:
        return
    lo, hi = gaps[0], gaps[0]
    for e in range(1, m):
        lo = min(lo, gaps[e])
        hi = max(hi, gaps[e])
    order_by_gap_within(gaps, m, lo, hi, contact, order, fill, bucket)


@inline
def order_by_gap_within(gaps, m, lo, hi, contact, order, fill, bucket):
    """order_by_gap with the gaps' least and largest, lo and hi, given. The buckets are
    even in the cube of about the centre distance: neighbours fill space, so their count
    grows as that cube, and the buckets hold one each (even in the gap, the far ones
    crowded into the last buckets: 1.05x as long with the insertion sort's inversions)."""
    if m == 0:
        return
    base = max(contact + lo, 0.25 * (hi - lo))      # > 0: about the nearest neighbour's distance
    bottom = base * base * base
    top = (hi - lo + base) ** 3
    scale = (m - 1) / (top - bottom) if top > bottom else 0.0
    for b in range(m + 1):
        fill[b] = 0
    for e in range(m):
        u = gaps[e] - lo + base
        b = min(int((u * u * u - bottom) * scale), m - 1)
        bucket[e] = b
        fill[b + 1] += 1
    for b in range(m):
        fill[b + 1] += fill[b]
    for e in range(m):
        b = bucket[e]
        order[fill[b]] = e
        fill[b] += 1
    for a in range(1, m):
        e = order[a]
        g = gaps[e]
        b = a - 1
        while b >= 0 and gaps[order[b]] > g:
            order[b + 1] = order[b]
            b -= 1
        order[b + 1] = e


@inline
def pair_entry(pair):
    """The pair of row_partners' near_pair entry (p, or -1 - p where i is its partner), by
    bits: which end of a pair a neighbour is, is a coin toss along a row (its branch
    was 0.95 paired)."""
    return pair ^ (pair >> 63)


@inline
def side_of(pair, out):
    """The column of `out` (pairs, 1 or 2) that takes a factor from near_pair's end: 1
    for the partner's factor when out has two, else 0."""
    return (pair >> 63) & (out.shape[1] - 1)


@inline
def row_scratch(n_owned, start, bstart):
    """The longest row (half-list row and transposed pairs) and the per-neighbour scratch
    of row_neighbours and order_by_gap for it."""
    longest = 0
    for i in range(n_owned):
        longest = max(longest, start[i + 1] - start[i] + bstart[i + 1] - bstart[i])
    gaps = np.empty(longest)
    dists = np.empty(longest)
    near_j = np.empty(longest, dtype=np.int64)
    near_code = np.empty(longest, dtype=np.int64)
    near_pair = np.empty(longest, dtype=np.int64)     # the pair, negative (-1 - p) where i is its partner
    order = np.empty(longest, dtype=np.uint64)        # unsigned: an index numba reads without a wraparound test
    bucket_fill = np.empty(longest + 1, dtype=np.int64)
    bucket = np.empty(longest, dtype=np.int64)
    return longest, gaps, dists, near_j, near_code, near_pair, order, bucket_fill, bucket


@inline
def row_partners(i, start, cols, codes, bstart, transposed, near_j, near_code, near_pair):
    """row_neighbours' partners, image codes and pairs alone; returns their count."""
    m = 0
    for p in range(start[i], start[i + 1]):
        near_j[m], near_code[m], near_pair[m] = cols[p], codes[p], p
        m += 1
    for q in range(bstart[i], bstart[i + 1]):
        near_j[m], near_code[m], near_pair[m] = transposed[q, 1], transposed[q, 2], -1 - transposed[q, 0]
        m += 1
    return m


@inline
def row_neighbours(i, x, radius, start, cols, codes, bstart, transposed, shift, near_j, near_code, near_pair, dists,
                   gaps):
    """The neighbours of owned i from its half-list row and the transposed pairs that
    name it: partner, image code, pair (negative, -1 - p, where i is the partner),
    centre distance and surface gap; returns their count."""
    m = row_partners(i, start, cols, codes, bstart, transposed, near_j, near_code, near_pair)
    for e in range(m):
        j, c = near_j[e], near_code[e]
        dx = x[j, 0] + shift[c, 0] - x[i, 0]
        dy = x[j, 1] + shift[c, 1] - x[i, 1]
        dz = x[j, 2] + shift[c, 2] - x[i, 2]
        dists[e] = math.sqrt(dx * dx + dy * dy + dz * dz)
        gaps[e] = dists[e] - radius[i] - radius[j]
    return m


EQUAL_LEVEL_BINS = 4096      # distance bins of equal_level_table over [2 r, cutoff]


@kernel
def equal_level_table(r, cutoff, column):
    """The mask level of equal spheres of radius r against their centre distance, per bin
    of EQUAL_LEVEL_BINS over [2 r, cutoff]: the level where it is the same at both edges
    of the bin, -1 where a level's edge lies within it (there equal_level computes it).
    The level is that of the pair factor, mask_level(1 - 2 F), which falls with distance."""
    levels = np.full(EQUAL_LEVEL_BINS, -1, dtype=np.int8)
    touch = r + r
    width = (cutoff - touch) / EQUAL_LEVEL_BINS
    if not width > 0.0:
        return levels, 0.0
    below = mask_level(1.0 - 2.0 * tabulated_view_factor_equal(touch, r, column))
    for b in range(EQUAL_LEVEL_BINS):
        above = mask_level(1.0 - 2.0 * tabulated_view_factor_equal(touch + (b + 1) * width, r, column))
        if above == below:
            levels[b] = below
        below = above
    return levels, 1.0 / width


@inline
def equal_level(distance, r, column, levels, per_bin):
    """mask_level(1 - 2 F) of equal spheres at centre distance `distance` (within the
    cutoff) from equal_level_table's bins (levels, per_bin = bins per unit distance), the
    pair factor F computed only in the bins that hold a level's edge."""
    touch = r + r
    level = levels[min(int((max(distance, touch) - touch) * per_bin), EQUAL_LEVEL_BINS - 1)]
    if level < 0:
        return mask_level(1.0 - 2.0 * tabulated_view_factor_equal(distance, r, column))
    return level


@kernel
def row_view_factors(x, radius, n_owned, start, rows, cols, codes, bstart, transposed, weight, out, shift,
                     points, ring_start, ring_theta, masks, cutoff, walls, height, exact, table):
    """The view factors of every owned particle i to its neighbours: those of its half
    list row (pairs p in start[i]:start[i+1], partner cols[p] at image codes[p]) and
    those whose rows list i (transpose_pairs; seen from i at the opposite image).
    Nearest surface first, the unshadowed pair factor scaled by the share of its cap's
    points no nearer neighbour took, and never more than what the nearer ones left of
    i's emission (1 - the factors so far), so a row sums to at most 1 by construction:
    the farthest neighbours, the hidden ones, are the ones that lose. The cap about the
    line of centres has the area of the pair factor, cos(half-angle) = 1 - 2F (no
    trigonometry). exact: the pair factor from the exact two-sphere integral
    (radiation/exact.py, tabulated in `table`), else the fit of 5.21-5.24. walls[0],
    walls[1]: whether the planes y = 0 and y = height take part; a plane within the
    cutoff of a centre is one more neighbour, after all the particles (each lies inside
    the planes, so in front of them), its cap the hemisphere facing it (unshadowed
    F = 1/2, exact for a sphere and a plane). masks: the
    cap masks of point_layout (empty: each cap is tested point by point, visible_share).
    The walk marks the caps' points; the neighbours that kept free points get their
    factors after it, in the same order (off the walk's chain). Equal spheres with masks:
    a cap's level comes from equal_level_table (the level is all the walk needs of a
    hidden neighbour), so only the seen ones' pair factors are computed, after the walk:
    the same factors, for half of the neighbours (0.935 paired).
    Adds weight[i] F_ij to out[p, 0] for i = rows[p] and weight[j] F_ji to out[p, 1];
    out of one column (pairs, 1) takes both in out[p, 0] (a pair's symmetric factor).
    Returns the view factors to the two planes (n_owned, 2)."""
    use_masks = masks.shape[0] > 0
    whole_line = masks.shape[1] == LINE_WORDS       # the points' bits and their count in one line: claim_bits
    words = (points.shape[0] + 63) // 64
    free_bits = np.zeros(max(words, LINE_WORDS), dtype=np.uint64)       # zero past the points
    F_wall = np.zeros((n_owned, 2))
    taken = np.zeros(points.shape[0], dtype=np.bool_)
    free = np.empty(1 + 2 * points.shape[0], dtype=np.int64)
    margin = 1.5 * math.sqrt(4.0 * math.pi / points.shape[0])      # beyond any direction's nearest point
    log_r = np.log(radius)
    equal = exact and radius.shape[0] > 0 and radius.min() == radius.max()
    column = np.ascontiguousarray(table[:, EQUAL_COLUMN])
    deferred = equal and use_masks                  # the pair factors after the walk
    levels, per_bin = equal_level_table(radius[0] if deferred else 0.5, cutoff if deferred else 0.0, column)
    longest, gaps, dists, near_j, near_code, near_pair, order, bucket_fill, bucket = row_scratch(n_owned, start,
                                                                                               bstart)
    pair_f = np.empty(longest)                         # per neighbour: the pair factor, -1 beyond the cutoff
    direction = np.empty((longest, 3))                 # and the line from i to it (a unit vector without masks)
    key = np.zeros(longest, dtype=np.uint64)           # the mask's row; unsigned, as `order` (the two: 0.94 paired)
    seen = np.zeros(longest + 1, dtype=np.int64)       # the neighbours that kept free points
    seen_share = np.zeros(longest + 1)                 # and what they kept of their caps' points (a count
    seen_of = np.ones(longest + 1)                     # of this many with the masks, a share of 1 without)
    for i in range(n_owned):
        m = row_partners(i, start, cols, codes, bstart, transposed, near_j, near_code, near_pair)
        # the planes within the cutoff of the centre, taken after the particles
        pending_lo = walls[0] != 0 and x[i, 1] <= cutoff
        pending_hi = walls[1] != 0 and height - x[i, 1] <= cutoff
        if use_masks:
            for w in range(words):
                free_bits[w] = ~np.uint64(0)
            if points.shape[0] % 64:
                free_bits[words - 1] = (np.uint64(1) << np.uint64(points.shape[0] % 64)) - np.uint64(1)
        else:
            _reset_free(taken, free)
        untaken = points.shape[0]
        left = 1.0                                # of i's emission, what no nearer neighbour took
        # every neighbour's distance, gap, direction, pair factor and mask entry before the
        # walk, in the partners' order: one pass over the positions (each read once) and no
        # reads through the sort's order (0.95 against doing them in gap order), so the
        # walk can start the read of the mask a few neighbours ahead (each is a miss in the
        # table). The gathers first, the square roots after them in a loop of their own,
        # which LLVM makes vector operations (one at a time, they bound the pass)
        for e in range(m):
            j, c = near_j[e], near_code[e]
            dx = x[j, 0] + shift[c, 0] - x[i, 0]
            dy = x[j, 1] + shift[c, 1] - x[i, 1]
            dz = x[j, 2] + shift[c, 2] - x[i, 2]
            direction[e, 0], direction[e, 1], direction[e, 2] = dx, dy, dz
            dists[e] = dx * dx + dy * dy + dz * dz
            gaps[e] = radius[j]
        for e in range(m):
            dist = math.sqrt(dists[e])
            dists[e] = dist
            gaps[e] = dist - radius[i] - gaps[e]
        lo, hi = math.inf, -math.inf
        for e in range(m):
            lo, hi = min(lo, gaps[e]), max(hi, gaps[e])
        if not use_masks:          # the masks' cells need only the line (cube_cell); the points' scan the unit vector
            for e in range(m):
                inv = 1.0 / dists[e] if dists[e] > 0.0 else 0.0
                direction[e, 0], direction[e, 1], direction[e, 2] = (direction[e, 0] * inv, direction[e, 1] * inv,
                                                                     direction[e, 2] * inv)
        order_by_gap_within(gaps, m, lo, hi, 2.0 * radius[i], order, bucket_fill, bucket)
        if deferred:                      # a level per neighbour, no pair factor yet (0: within the cutoff)
            for e in range(m):           # the cells apart: a loop without branches, vector operations
                key[e] = cube_cell(direction[e, 0], direction[e, 1], direction[e, 2])
            for e in range(m):
                dist = dists[e]
                pair_f[e] = 0.0 if dist <= cutoff and dist > 0.0 else -1.0
                key[e] += equal_level(dist, radius[i], column, levels, per_bin) * CELLS
        elif equal:                         # one radius: the table's column
            for e in range(m):
                dist = dists[e]
                f = tabulated_view_factor_equal(dist, radius[i], column)
                pair_f[e] = f if dist <= cutoff and dist > 0.0 else -1.0
        else:
            for e in range(m):
                dist = dists[e]
                pair_f[e] = -1.0
                if dist > cutoff or dist == 0.0:
                    continue
                j = near_j[e]
                pair_f[e] = unshadowed_factor(dist, radius[i], radius[j], log_r[j] - log_r[i], exact, table)
        if use_masks and not deferred:
            for e in range(m):
                key[e] = mask_key(direction[e, 0], direction[e, 1], direction[e, 2], 1.0 - 2.0 * pair_f[e])
        o = 0                                     # the next particle in gap order
        n_seen = 0
        while untaken > 0 and o < m:      # all points marked: the rest is hidden
            q = o
            e = order[q]
            o += 1
            f = pair_f[e]
            if f < 0.0:                           # beyond the cutoff
                continue
            if use_masks:
                ahead = q + MASK_AHEAD
                if ahead < m:
                    a = order[ahead]
                    if pair_f[a] >= 0.0:
                        prefetch_item(masks, key[a])
                further = q + 2 * MASK_AHEAD
                if further < m:                      # and its entry, added to if it is seen
                    prefetch_item(out, pair_entry(near_pair[order[further]]))
                # masked_share written out: called, it costs an atomic reference count
                # on each of its array arguments per neighbour (numba keeps them through its branches)
                row = key[e]
                if whole_line:            # the words as one vector (0.93 against a loop over them, paired)
                    marked = claim_bits(masks, row, free_bits)
                    inside = int(masks[row, LINE_WORDS - 1])
                else:
                    inside = int(masks[row, words])
                    marked = 0
                    for w in range(words):
                        hit = masks[row, w] & free_bits[w]
                        marked += popcount(hit)
                        free_bits[w] ^= hit
                visible, of = float(marked), float(inside)     # divided only if seen (0.96 paired)
            else:
                visible, marked = visible_share(points, ring_start, ring_theta, taken, free, margin, direction[e, 0],
                                                direction[e, 1], direction[e, 2], 1.0 - 2.0 * f)
                of = 1.0
            untaken -= marked
            # kept if it kept points, without a branch: whether it did is a coin toss near
            # the front of the walk (the hidden, most of the far ones, end here)
            seen[n_seen] = e
            seen_share[n_seen] = visible
            seen_of[n_seen] = of
            n_seen += 1 if visible > 0.0 else 0
        # the seen neighbours in gap order, each at most what the nearer ones left (the walk
        # ran on to the last free point: those after the one that took the rest get 0, as
        # if it had stopped there)
        for s in range(n_seen):
            e = seen[s]
            f = tabulated_view_factor_equal(dists[e], radius[i], column) if deferred else pair_f[e]
            f = min(f * (seen_share[s] / seen_of[s]), left)
            if f == 0.0:
                continue
            left -= f
            pair = near_pair[e]
            out[pair_entry(pair), side_of(pair, out)] += weight[i] * f
        # the planes after every particle: a particle lies inside both, so in front of a
        # plane along any line from i that reaches both (taken at its surface gap, a
        # plane i touches took the whole half of its emission that its neighbours on the
        # plane hide in part: 0.5 against 0.28-0.42 by ray tracing for spheres on a wall)
        for w in range(2):
            if not (pending_lo if w == 0 else pending_hi) or untaken == 0 or left <= 0.0:
                continue
            if use_masks:
                visible, marked = masked_share(masks, free_bits, mask_key(0.0, 2.0 * w - 1.0, 0.0, 0.0))
            else:
                visible, marked = visible_share(points, ring_start, ring_theta, taken, free, margin, 0.0,
                                                2.0 * w - 1.0, 0.0, 0.0)
            untaken -= marked
            f = min(0.5 * visible, left)
            F_wall[i, w] = f
            left -= f
    return F_wall


@kernel
def half_pair_rows(start):
    """The row of every half pair (int32: what a pair costs; np.repeat took 0.3 s on 13
    million pairs)."""
    rows = np.empty(start[start.shape[0] - 1], dtype=np.int32)
    for i in range(start.shape[0] - 1):
        for p in range(start[i], start[i + 1]):
            rows[p] = i
    return rows


def view_factors(positions, radii, *, surface_points=400, cutoff=None, box=None, solid_angle="exact",
                 shadowing="points", beam_rays=64, timings=None):
    """View factors F[i, j] (scipy.sparse.csr_matrix) from particle i to particle j,
    summed over all periodic images of j that i sees within `cutoff` (largest
    centre-to-centre distance; None: three times the largest diameter). box: the
    periodic box lengths, or None for no periodic images. solid_angle: "fit" (the
    dissertation's corrected solid angle, 5.21-5.24) or "exact" (the two-sphere integral).
    shadowing: "points" (surface_points judged from i's centre, 5.10-5.20) or "beams"
    (radiation/beams.py: beam_rays lines per pair, with the emitter's parallax).
    timings: a dict that receives the seconds of the rows kernel ("rows"), the update a run makes.

    The same kernels as a run: the images within the cutoff of the box are added as
    explicit copies (as ghosts are), pairs come from a cell list, so the cost grows
    with N, not N^2."""
    x = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
    r = np.ascontiguousarray(radii, dtype=np.float64).reshape(-1)
    n = len(r)
    cutoff = float(cutoff) if cutoff is not None else 3.0 * 2.0 * float(r.max())
    owner = np.arange(n)
    if box is not None:
        lengths = np.asarray(box, dtype=np.float64)
        x = x - lengths * np.floor(x / lengths)
        reach = [int(math.ceil(cutoff / length)) for length in lengths]
        copies, owners = [x], [owner]
        for k in np.array(np.meshgrid(*[np.arange(-m, m + 1) for m in reach], indexing="ij")).reshape(3, -1).T:
            if not k.any():
                continue
            shifted = x + k * lengths
            near = np.all((shifted >= -cutoff) & (shifted < lengths + cutoff), axis=1)
            copies.append(shifted[near]), owners.append(owner[near])
        x, owner = np.concatenate(copies), np.concatenate(owners)
    origin = x.min(axis=0) - cutoff
    frame = Frame(origin, x.max(axis=0) + cutoff - origin, np.zeros(3, dtype=np.int64))
    nlist = NeighbourList(frame, 2.0 * float(r.max()), cutoff - 2.0 * float(r.min()))
    order = nlist.sort_order(x, n)                     # the originals in cell order, the copies after
    sorted_to_original = np.concatenate([order, owner[n:]])
    x = np.ascontiguousarray(np.concatenate([x[:n][order], x[n:]]))
    radius = np.ascontiguousarray(r[sorted_to_original])
    nlist.build(x, radius, n, np.ones(3), 0.0)
    start, cols, codes = nlist.start, nlist.partners[:nlist.n_pairs], nlist.images[:nlist.n_pairs]
    rows = half_pair_rows(start)
    bstart, transposed = transpose_pairs(n, start, rows, cols, codes)
    F = np.zeros((len(cols), 2))                       # F_ij, F_ji of each half pair
    pairs = (n, start, rows, cols, codes, bstart, transposed, np.ones(len(radius)), F, np.zeros((27, 3)))
    if shadowing == "beams":
        from .beams import beam_pattern, beam_view_factors     # here: beams.py imports this module
        pattern = beam_pattern(beam_rays)
        started = time.perf_counter()
        beam_view_factors(x, radius, sorted_to_original, *pairs, pattern, beam_rays, cutoff,
                          np.zeros(2, dtype=np.int64), 0.0, solid_angle == "exact", exact_table())
    else:
        if surface_points not in _POINTS:
            points = equal_area_points(surface_points)
            _POINTS[surface_points] = (points, *point_layout(points))
        started = time.perf_counter()
        row_view_factors(x, radius, *pairs, *_POINTS[surface_points], cutoff, np.zeros(2, dtype=np.int64), 0.0,
                         solid_angle == "exact", exact_table())
    if timings is not None:
        timings["rows"] = time.perf_counter() - started
    owned = cols < n                                   # pairs to the image copies: only i's side is a row
    i_of, j_of = sorted_to_original[rows], sorted_to_original[cols]
    matrix = scipy.sparse.csr_matrix((np.concatenate([F[:, 0], F[owned, 1]]),
                                      (np.concatenate([i_of, j_of[owned]]), np.concatenate([j_of, i_of[owned]]))),
                                     shape=(n, n))     # images summed
    matrix.eliminate_zeros()
    return matrix


_POINTS = {}
