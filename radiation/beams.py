"""Shadowing by beams: view factors with the parallax of the emitter's own size
(`radiation.shadowing = "beams"`; the default is the dissertation's surface points).

Judging shadows from i's centre (the surface-point model, 5.3.3) errs where the
blocker is close to i: from the part of i's surface beside the blocker the far
sphere is seen past it, and from the centre it is not (three spheres, Fig. 5.11:
+20 % and -11 % of the unshadowed factor at alpha = 25-30 deg). Here the exchange
between i and a neighbour k is a beam of lines, and the shadowed factor is the
exact unshadowed pair factor times the beam's transmittance:

- A line from i to k meets the plane through i's centre normal to the axis at a
  point r_i a of i's projected disc and the plane through k's centre at r_k b. The
  lines between two spheres have the measure d(omega) dA_perp; in a and b it is
  cos^4(theta) dA_a dA_b / D^2 (theta the line's tilt against the axis), uniform
  near the axis because a Lambertian sphere is equally bright over its projected
  disc. The beam is a fixed set of lines (a_m, b_m), a rank-1 lattice in the unit
  disc x disc (BEAM_LATTICES), weighted by cos^4 theta; its frame is turned towards
  the blockers, so the result turns with the scene (no preferred axes).
- A neighbour j (within the cutoff of both ends, its centre between the two centres'
  planes) blocks line m where the line's stretch between those planes passes within
  r_j of j's centre. Every line is a tube with the
  spacing of the lattice at j, so the edge is soft: a line is blocked by the share
  of its tube inside j, and a line that several block keeps the product of what each
  leaves (side-by-side blockers that together cover the beam hide it).
- Neighbours go nearest surface first; each gets at most what the nearer ones left
  of i's emission, so a row sums to at most 1 by construction. A plane (walls) is a
  neighbour after all the particles (each lies inside it, so in front of it) that
  takes what they do not of the half of i's emission facing it (F = 1/2 unshadowed).
- Weak beams (longer cutoffs) need fewer lines for the same error in units of the
  touching pair's factor: far pairs get half or a quarter of the lines.
- A pair's beam is the same from either end (its blockers are the particles within
  the cutoff of both, its lines start on the disc of the end with the smaller id), so
  it is traced once, and a pair split between two ranks gets the same beam on both.

Against ray tracing (tests/test_beams.py, jobs/bench/README.md): three spheres within
2.5 % of the unshadowed factor for alpha >= 25 deg (the centre view: 22 %); an
interior particle of a dense bed per neighbour 0.23-0.30 % on average and 1.7-3.3 % at
most of the touching pair's factor (centre view: 1.3 % and 7-9 %).
"""
import math

import numpy as np

from pdem.jit import inline, kernel

from .view_factors import order_by_gap, pair_entry, row_neighbours, row_scratch, side_of, unshadowed_factor

# lines: (Korobov generator g, shift, disc map), the best of jobs/bench/beam_lattices.py
# (the lowest RMS error of the soft blocked fraction over 3,000 random blocker
# configurations against 20,000 Halton lines): RMS 1.9 / 1.2 / 0.9 / 0.6 % and at most
# 8.2 / 5.6 / 4.0 / 3.2 % of the beam for 16 / 32 / 64 / 128 lines.
BEAM_LATTICES = {
    16: (3, (0.6647110456347584, 0.8759041621624336, 0.08111273182984957, 0.7492057337414374), "polar"),
    32: (7, (0.6030128233485431, 0.49089789063526446, 0.2815221485316234, 0.8616384539929107), "polar"),
    64: (41, (0.035345970699447005, 0.13227372832989281, 0.07121678530001618, 0.2265456309685695), "concentric"),
    128: (89, (0.61267425204625, 0.21489047852309362, 0.24324187727434732, 0.053505864221797705), "concentric"),
}
BEAM_RAYS = (32, 64, 128)      # radiation.beam_rays: the lines of the strongest beams
MIN_RAYS = 16
# A beam's lines by its pair's separation: the pattern's error is a share of the pair's
# factor, so the weaker beams of far pairs need fewer lines for the same error in units
# of the touching pair's factor: beyond STRONG_APART (equal spheres 3.5 d apart) half
# the lines, beyond WEAK_APART a quarter. Within the default 3 d cutoff every beam has
# them all: at half, a partly hidden beam at 3 d erred by up to 3.5 % of its factor.
STRONG_APART, WEAK_APART = 3.5, 7.0     # centre distance over r_i + r_j


def _disc(u, v, mapping):
    """A point of the unit disc from the unit square (area-preserving)."""
    if mapping == "polar":
        radius, angle = np.sqrt(u), 2.0 * np.pi * v
    else:                                    # Shirley-Chiu concentric map: keeps strata compact
        a, b = 2.0 * u - 1.0, 2.0 * v - 1.0
        first = np.abs(a) > np.abs(b)
        radius = np.where(first, a, b)
        safe_a, safe_b = np.where(a == 0.0, 1.0, a), np.where(b == 0.0, 1.0, b)
        angle = np.where(first, 0.25 * np.pi * b / safe_a, 0.5 * np.pi - 0.25 * np.pi * a / safe_b)
    return radius * np.cos(angle), radius * np.sin(angle)


def lattice_lines(rays, generator, shift, mapping):
    """The (a, b) of a rank-1 lattice of `rays` points in [0, 1)^4 mapped to disc x disc."""
    z = np.array([1, generator, generator ** 2 % rays, generator ** 3 % rays])
    u = (np.arange(rays)[:, None] * z[None, :] / rays + np.asarray(shift)[None, :]) % 1.0
    ax, ay = _disc(u[:, 0], u[:, 1], mapping)
    bx, by = _disc(u[:, 2], u[:, 3], mapping)
    return ax, ay, bx, by


@inline
def beam_levels(rays):
    """The lines of a beam by its strength: `rays` for the strong ones, half and a
    quarter (at least MIN_RAYS) for pairs beyond STRONG_APART and WEAK_APART."""
    return rays, max(MIN_RAYS, rays // 2), max(MIN_RAYS, rays // 4)


def beam_pattern(rays):
    """(4, lines of the three levels): a_x, a_y, b_x, b_y of the beams' lines, the
    levels of beam_levels one after the other."""
    if rays not in BEAM_RAYS:
        raise ValueError(f"beam rays must be one of {BEAM_RAYS}, got {rays}")
    columns = []
    for count in beam_levels(rays):
        ax, ay, bx, by = lattice_lines(count, *BEAM_LATTICES[count])
        columns.append(np.stack([ax, ay, bx, by]))
    return np.ascontiguousarray(np.concatenate(columns, axis=1))


@kernel
def beam_transmittance(pattern, lo, rays, trans, wx, wy, w2, inv_w2, near, blockers, place, ux, uy, uz, distance,
                       r_i, r_k, k, flip, rel, dist2, rad, n, cutoff):
    """Transmittance of the beam between i (at the origin) and its neighbour k (index k
    of the n neighbours: relative positions rel (3, n), squared centre distances dist2,
    radii rad; direction u, centre distance `distance`, radius r_k) past the other
    neighbours within the cutoff of both. The same from either end: the blockers, the
    frame and the lines are those of the pair, not of the end that computes it (flip:
    the lines start on k's disc, the end with the smaller id, and the frame is k's).
    The beam's lines are pattern[:, lo:lo + rays]; trans, wx, wy, w2, inv_w2 are
    scratch of at least that length, near and blockers of the neighbours', place (5, n)."""
    inv_d = 1.0 / distance
    cut2 = cutoff * cutoff
    # which neighbours come within reach of the beam between the two centres' planes
    # (widened by their radius) and within the cutoff of both ends: a branch-free pass,
    # then their indices gathered without a branch
    for q in range(n):
        r_j = rad[q]
        t = rel[0, q] * ux + rel[1, q] * uy + rel[2, q] * uz
        s = min(1.0, max(0.0, t * inv_d))
        reach = r_j + r_i + s * (r_k - r_i)
        from_k = dist2[q] - 2.0 * t * distance + distance * distance      # |x_j - x_k|^2
        near[q] = ((t > 0.0) & (t < distance) & (dist2[q] - t * t < reach * reach) & (from_k <= cut2)
                   & (from_k > 0.0))
    near[k] = False
    count = 0
    for q in range(n):
        blockers[count] = q
        count += near[q]
    if count == 0:
        return 1.0
    # the beam's frame: e1 towards the blockers (their lateral offsets weighted by the
    # solid angle they fill from both ends), so the lines sit alike against them
    # whatever the orientation of the whole (rotating the scene rotates the result with
    # it), in any order of the neighbours (ties in a lattice) and from either end
    e1x, e1y, e1z, size = 0.0, 0.0, 0.0, 0.0
    for b in range(count):
        q = blockers[b]
        t = rel[0, q] * ux + rel[1, q] * uy + rel[2, q] * uz
        w = rad[q] * rad[q] / (dist2[q] * (dist2[q] - 2.0 * t * distance + distance * distance))
        lx, ly, lz = rel[0, q] - t * ux, rel[1, q] - t * uy, rel[2, q] - t * uz
        e1x, e1y, e1z = e1x + w * lx, e1y + w * ly, e1z + w * lz
        size += w * math.sqrt(lx * lx + ly * ly + lz * lz)
    if e1x * e1x + e1y * e1y + e1z * e1z <= 1e-12 * size * size:      # balanced about the axis
        # any normal, the same from both ends: from the axis' absolute direction
        vx, vy, vz = (-ux, -uy, -uz) if flip else (ux, uy, uz)
        if abs(vx) < 0.9:
            e1x, e1y, e1z = 0.0, -vz, vy
        else:
            e1x, e1y, e1z = vz, 0.0, -vx
    norm = 1.0 / math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x * norm, e1y * norm, e1z * norm
    e2x, e2y, e2z = uy * e1z - uz * e1y, uz * e1x - ux * e1z, ux * e1y - uy * e1x
    # the pair's own ends: the lines start on the disc of `start` and end on `end`'s
    r_start, r_end = (r_k, r_i) if flip else (r_i, r_k)
    ax, ay, bx, by = pattern[0, lo:lo + rays], pattern[1, lo:lo + rays], pattern[2, lo:lo + rays], pattern[3, lo:lo + rays]
    # each line from r_start a (in the start's plane) along w = (r_end b - r_start a, D)
    d2 = distance * distance
    for m in range(rays):
        wx[m] = r_end * bx[m] - r_start * ax[m]
        wy[m] = r_end * by[m] - r_start * ay[m]
        w2[m] = d2 + wx[m] * wx[m] + wy[m] * wy[m]
        inv_w2[m] = 1.0 / w2[m]
        trans[m] = 1.0
    # every blocker's place in the pair's frame (from k: axial D - t, e2 reversed)
    for b in range(count):
        q = blockers[b]
        r_j = rad[q]
        t = rel[0, q] * ux + rel[1, q] * uy + rel[2, q] * uz
        c1 = rel[0, q] * e1x + rel[1, q] * e1y + rel[2, q] * e1z
        c2 = rel[0, q] * e2x + rel[1, q] * e2y + rel[2, q] * e2z
        if flip:
            t, c2 = distance - t, -c2
        s = min(1.0, max(0.0, t * inv_d))
        wa, wb = (1.0 - s) * r_start, s * r_end
        place[0, b] = c1
        place[1, b] = c2
        place[2, b] = t
        place[3, b] = r_j * r_j
        # a line's tube at j: the beam's cross-section there shared among the lines;
        # (|p|^2 - r_j^2) / 2 r_j: the distance outside j near its edge, no root
        place[4, b] = 1.0 / (4.0 * r_j * math.sqrt((wa * wa + wb * wb) / rays) + 1e-300)
    for b in range(count):
        c1, c2, t, r_j2, inv_tube = place[0, b], place[1, b], place[2, b], place[3, b], place[4, b]
        tD = t * distance
        t2 = t * t
        for m in range(rays):
            # squared distance from j's centre to line m, between the centres' planes
            px = c1 - r_start * ax[m]
            py = c2 - r_start * ay[m]
            along = px * wx[m] + py * wy[m] + tD
            lam = min(1.0, max(0.0, along * inv_w2[m]))
            dd = px * px + py * py + t2 - lam * (2.0 * along - lam * w2[m])
            trans[m] *= 1.0 - min(1.0, max(0.0, 0.5 - (dd - r_j2) * inv_tube))
    # lines weighted by cos^4 of their tilt
    seen, total = 0.0, 0.0
    for m in range(rays):
        c = d2 * inv_w2[m]                # cos^2 of the tilt: D^2 / |w|^2
        seen += c * c * trans[m]
        total += c * c
    return seen / total


@kernel
def beam_view_factors(x, radius, ids, n_owned, start, rows, cols, codes, bstart, transposed, weight, out, shift,
                      pattern, rays, cutoff, walls, height, exact, table):
    """row_view_factors (radiation/view_factors.py: the same pairs, arguments and
    outputs; ids: the particles' ids, which end of a pair its beam starts from) with
    the shadows of beams (pattern: beam_pattern) instead of surface points; rays: the
    radiation.beam_rays it was made for. A pair's beam is the same from both ends, so
    it is traced once, in the row of its half pair. Returns the view factors to the
    two planes (n_owned, 2)."""
    F_wall = np.zeros((n_owned, 2))
    level_size = beam_levels(rays)
    log_r = np.log(radius)
    longest, gaps, dists, near_j, near_code, near_pair, order, bucket_fill, bucket = row_scratch(n_owned, start,
                                                                                               bstart)
    rel = np.empty((3, longest))                       # relative position, squared distance, radius
    rel_dist2 = np.empty(longest)
    rel_rad = np.empty(longest)
    near = np.empty(longest, dtype=np.bool_)
    trans = np.empty(rays)
    line_wx, line_wy, line_w2, line_inv_w2 = np.empty(rays), np.empty(rays), np.empty(rays), np.empty(rays)
    blockers = np.empty(longest, dtype=np.int64)
    place = np.empty((5, longest))
    towards = np.zeros(2)
    transmitted = np.ones(start[n_owned])              # per half pair within the cutoff
    # the beams, once per pair: each half pair in its row
    for i in range(n_owned):
        m = row_neighbours(i, x, radius, start, cols, codes, bstart, transposed, shift, near_j, near_code, near_pair,
                           dists, gaps)
        for e in range(m):
            j, c = near_j[e], near_code[e]
            for k in range(3):
                rel[k, e] = x[j, k] + shift[c, k] - x[i, k]
            rel_dist2[e] = dists[e] * dists[e]
            rel_rad[e] = radius[j]
        for e in range(m):
            p = near_pair[e]
            dist = dists[e]
            if p < 0 or dist > cutoff or dist == 0.0:
                continue
            j = near_j[e]
            # lines by the pair's separation (the same from both ends): all within 3.5
            # diameters of equal spheres, half to 7, a quarter beyond
            apart = dist / (radius[i] + radius[j])
            if apart <= STRONG_APART:
                lo, lines = 0, level_size[0]
            elif apart <= WEAK_APART:
                lo, lines = level_size[0], level_size[1]
            else:
                lo, lines = level_size[0] + level_size[1], level_size[2]
            inv = 1.0 / dist
            transmitted[p] = beam_transmittance(pattern, lo, lines, trans, line_wx, line_wy, line_w2, line_inv_w2,
                                                near, blockers, place, rel[0, e] * inv, rel[1, e] * inv,
                                                rel[2, e] * inv, dist, radius[i], radius[j], e, ids[j] < ids[i], rel,
                                                rel_dist2, rel_rad, m, cutoff)
    # the rows: nearest first, each neighbour at most what the nearer ones left (the
    # neighbours gathered again: a row needs the beams of its transposed pairs, traced
    # in other rows above)
    for i in range(n_owned):
        m = row_neighbours(i, x, radius, start, cols, codes, bstart, transposed, shift, near_j, near_code, near_pair,
                           dists, gaps)
        order_by_gap(gaps, m, 2.0 * radius[i], order, bucket_fill, bucket)
        # the planes within the cutoff of the centre, after the particles: what they
        # send into a plane's half-space, it does not get
        pending_lo = walls[0] != 0 and x[i, 1] <= cutoff
        pending_hi = walls[1] != 0 and height - x[i, 1] <= cutoff
        towards[0] = towards[1] = 0.0             # the particles' factors into each plane's half
        left = 1.0                                # of i's emission, what no nearer neighbour took
        for q in range(m):
            if left <= 0.0:
                break
            e = order[q]
            dist = dists[e]
            if dist > cutoff or dist == 0.0:
                continue
            j = near_j[e]
            f = unshadowed_factor(dist, radius[i], radius[j], log_r[j] - log_r[i], exact, table)
            p = near_pair[e]
            f = min(f * transmitted[pair_entry(p)], left)
            left -= f
            if pending_lo or pending_hi:
                # the part of j's cap (seen from i's centre, of the area of f) beyond
                # each plane's horizon: a disc's segment beyond a chord
                c = near_code[e]
                uy = (x[j, 1] + shift[c, 1] - x[i, 1]) / dist
                sin_half = math.sqrt(max(1e-300, 1.0 - (1.0 - 2.0 * f) ** 2))
                for w2 in range(2):
                    side = (-uy if w2 == 0 else uy) / sin_half
                    if side >= 1.0:
                        towards[w2] += f
                    elif side > -1.0:
                        towards[w2] += f * (math.acos(-side) + side * math.sqrt(1.0 - side * side)) / math.pi
            out[pair_entry(p), side_of(p, out)] += weight[i] * f
        for w in range(2):
            if (pending_lo if w == 0 else pending_hi) and left > 0.0:
                f = min(max(0.0, 0.5 - towards[w]), left)
                F_wall[i, w] = f
                left -= f
    return F_wall
