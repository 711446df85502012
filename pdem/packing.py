"""Start states made from a seed: sizes drawn from the scene's distribution, then a
random packing (insert at random, inflate in stages, push overlapping pairs apart)
or a simple-cubic lattice. Reproducible: the same seed gives the same state."""
import math

import numpy as np

from .errors import SceneError
from .jit import as_index, inline, kernel, prefetch_item
from .box import image_shifts, minimum_image
from .neighbours import Frame, NeighbourList, axis_cell, pair_rows


def draw_diameters(p, n, rng):
    kind = p.size_distribution
    if kind == "monodisperse":
        return np.full(n, p.diameter)
    if kind == "uniform":
        return rng.uniform(p.min_diameter, p.max_diameter, n)
    if kind == "lognormal":
        s = p.lognormal_sigma
        z = rng.standard_normal(n)
        while True:  # truncate at 3 sigma by redrawing
            bad = np.abs(z) > 3.0
            if not bad.any():
                break
            z[bad] = rng.standard_normal(int(bad.sum()))
        return p.diameter * np.exp(s * z)
    fractions = np.asarray(p.number_fractions, dtype=float)
    return rng.choice(np.asarray(p.diameters), size=n, p=fractions / fractions.sum())


@kernel
def push_apart(x, radius, pair_row, nbr_j, nbr_image, n_pairs, shift, walls, height, relax, fixed, z_limits):
    """One Gauss-Seidel sweep removing a fraction `relax` of every overlap of the list,
    each move seen by the pairs after it (converges in half the sweeps of Jacobi; big
    spheres move less). Partner j sits at its image nbr_image (shift table of
    pdem.box.image_shifts) fixed at the list's build, so positions are wrapped only
    at rebuilds (wrap_into_box). fixed[i]: particle i does not move (the frozen
    context of a block face), or an empty array: all move. walls: centres are kept
    within a radius of y = 0 and y = height. z_limits = (lo, hi): moved centres are kept
    within them (the layer healing a block face stays off the particles beyond the
    held ones around it; (-inf, inf): no limit). Returns the largest overlap met,
    relative to the smaller diameter of its pair. The first n_pairs pairs of the list,
    in its order (pair_row[k]: the row of pair k: one loop over the pairs, not one per
    row, whose end was mispredicted at every row)."""
    any_fixed = fixed.shape[0] == x.shape[0]
    worst = 0.0
    for k in range(as_index(n_pairs)):
        i = as_index(pair_row[k])
        j = as_index(nbr_j[k])
        code = as_index(nbr_image[k])
        dx = x[i, 0] - x[j, 0] - shift[code, 0]
        dy = x[i, 1] - x[j, 1] - shift[code, 1]
        dz = x[i, 2] - x[j, 2] - shift[code, 2]
        d2 = dx * dx + dy * dy + dz * dz
        reach = radius[i] + radius[j]
        if d2 >= reach * reach:
            continue
        r = math.sqrt(d2)
        overlap = reach - r
        rel = overlap / (2.0 * min(radius[i], radius[j]))
        if rel > worst:
            worst = rel
        if r == 0.0:
            dx, dy, dz, r = 1e-9, 0.0, 0.0, 1e-9
        vi = radius[i] ** 3
        vj = radius[j] ** 3
        wi = vj / (vi + vj)
        if any_fixed:
            if fixed[i] and fixed[j]:
                continue
            wi = 0.0 if fixed[i] else (1.0 if fixed[j] else wi)
        s = relax * overlap / r
        x[i, 0] += s * wi * dx
        x[i, 1] += s * wi * dy
        x[i, 2] += s * wi * dz
        x[j, 0] -= s * (1.0 - wi) * dx
        x[j, 1] -= s * (1.0 - wi) * dy
        x[j, 2] -= s * (1.0 - wi) * dz
        for m in (i, j):
            if any_fixed and fixed[m]:
                continue
            if walls:
                if x[m, 1] < radius[m]:
                    x[m, 1] = radius[m]
                elif x[m, 1] > height - radius[m]:
                    x[m, 1] = height - radius[m]
            if x[m, 2] < z_limits[0]:
                x[m, 2] = z_limits[0]
            elif x[m, 2] > z_limits[1]:
                x[m, 2] = z_limits[1]
    return worst


@kernel
def push_off_walls(x, radius, rows, height, move, fixed):
    """Keeps the centres of the first `rows` particles (but the fixed) a radius off the
    planes y = 0 and y = height (move=False: only measures); returns the largest overlap
    with a plane found, relative to the diameter (as the tolerance counts it). push_apart
    keeps off the planes only the particles it moves, at the radii of the stage: one
    clamped in an early stage and not moved since sat up to 0.12 d inside its plane at
    full size (measured at 60,000, monodisperse and 0.5-1.5 d)."""
    any_fixed = fixed.shape[0] == x.shape[0]
    worst = 0.0
    for i in range(rows):
        r = radius[i]
        worst = max(worst, max(r - x[i, 1], x[i, 1] + r - height) / (2.0 * r))
        if move and not (any_fixed and fixed[i]):
            x[i, 1] = min(max(x[i, 1], r), height - r)
    return worst


@inline
def _cell_seen_from(c, count, wraps, length):
    """Cell c of an axis of `count` cells (_stencil_cell: -1 beyond a face that does not
    wrap), and the shift of its spheres as seen from the side of c."""
    shift = 0.0 if 0 <= c < count else (length if c < 0 else -length)
    return _stencil_cell(c, count, wraps), shift


@kernel
def insert_sequentially(candidates, next_candidate, order, done, radius, y_low, y_span, box, periodic, side, ncell,
                        slots, counts, x):
    """Random sequential insertion: particles order[done:], in turn, each at the first
    of the candidates (uniform in the unit cube, from next_candidate on) where its
    sphere of `radius` overlaps none placed before, mapped into the box (y into
    y_low + y_span u, walls' room). The placed spheres are kept by cell: slots[cell, k] =
    x, y, z, r, counts[cell] of them; cells of `side`, at least twice the largest
    diameter, so the spheres a candidate can touch lie in the 2 x 2 x 2 cells around the
    corner of its cell it is nearest to (8 cells of ~3 spheres read faster than 27 of
    ~1), ncell per axis, at least 2 along a periodic axis. Returns (particles done, next
    candidate, 1 if a cell is full (grow the slots and call again), else 0: all done, or
    the candidates ran out)."""
    capacity = slots.shape[1]
    c = next_candidate
    for k in range(done, order.shape[0]):
        i = as_index(order[k])
        r = radius[i]
        while True:
            if c >= candidates.shape[0]:
                return k, c, 0
            ahead = c + INSERTION_LOOKAHEAD     # its cells read now: each candidate's are apart in memory
            if ahead < candidates.shape[0]:
                qx = candidates[ahead, 0] * box[0] / side[0]
                qy = candidates[ahead, 1] * box[1] / side[1]
                qz = candidates[ahead, 2] * box[2] / side[2]
                lx, ly, lz = int(qx + 0.5) - 1, int(qy + 0.5) - 1, int(qz + 0.5) - 1
                for ax in range(2):
                    for ay in range(2):
                        run = ((lx + ax) % ncell[0] * ncell[1] + (ly + ay) % ncell[1]) * ncell[2]
                        for az in range(2):
                            prefetch_item(slots, run + (lz + az) % ncell[2])
                        prefetch_item(counts, run + (lz + 1) % ncell[2])
            px = candidates[c, 0] * box[0]
            py = y_low[i] + candidates[c, 1] * y_span[i]
            pz = candidates[c, 2] * box[2]
            c += 1
            # the lower of the two cells per axis: the home cell's neighbour on p's side
            low = (int(px / side[0] + 0.5) - 1, int(py / side[1] + 0.5) - 1, int(pz / side[2] + 0.5) - 1)
            free = True
            for ax in range(2):
                cx, sx = _cell_seen_from(low[0] + ax, ncell[0], periodic[0], box[0])
                if cx < 0:
                    continue
                for ay in range(2):
                    cy, sy = _cell_seen_from(low[1] + ay, ncell[1], periodic[1], box[1])
                    if cy < 0:
                        continue
                    for az in range(2):
                        cz, sz = _cell_seen_from(low[2] + az, ncell[2], periodic[2], box[2])
                        if cz < 0:
                            continue
                        cell = (cx * ncell[1] + cy) * ncell[2] + cz
                        for m in range(counts[cell]):
                            dx = px - slots[cell, m, 0] + sx
                            dy = py - slots[cell, m, 1] + sy
                            dz = pz - slots[cell, m, 2] + sz
                            reach = r + slots[cell, m, 3]
                            free &= dx * dx + dy * dy + dz * dz >= reach * reach
                        if not free:
                            break
                    if not free:
                        break
                if not free:
                    break
            if free:
                cell = ((min(int(px / side[0]), ncell[0] - 1) * ncell[1] + min(int(py / side[1]), ncell[1] - 1))
                        * ncell[2] + min(int(pz / side[2]), ncell[2] - 1))
                if counts[cell] == capacity:
                    return k, c - 1, 1
                slots[cell, counts[cell], 0] = px
                slots[cell, counts[cell], 1] = py
                slots[cell, counts[cell], 2] = pz
                slots[cell, counts[cell], 3] = r
                counts[cell] += 1
                x[i, 0] = px
                x[i, 1] = py
                x[i, 2] = pz
                break
    return order.shape[0], c, 0


INSERTION_CROWD = 512     # spheres per cell on average beyond which sequential_insertion declines (400: 7 us a sphere)
INSERTION_DRAWS = 100     # draws per sphere beyond which it declines (random_packing's phi 0.18 takes 3.3)
INSERTION_LOOKAHEAD = 4   # draws ahead whose cells insert_sequentially prefetches (half the time; 8 or 16 no better)


def sequential_insertion(radius, wall_radius, box, walls, rng):
    """Positions of spheres of `radius` none of which overlap, placed one after the other
    (largest first) where uniform draws from `rng` find room (insert_sequentially); y
    kept wall_radius off the walls. None where the box is under four largest diameters
    along a periodic axis, where the cells would hold more than INSERTION_CROWD spheres on
    average (sizes that wide: a draw would read them all), or where INSERTION_DRAWS per
    sphere did not place them all (past saturation); then uniform draws do."""
    n = len(radius)
    periodic = np.array([True, not walls, True])
    # cells twice the largest diameter wide (insert_sequentially reads 8 of them), and not
    # under the volume per sphere
    side = max(4.0 * float(radius.max()), float(np.prod(box) / n) ** (1.0 / 3.0)) if n else 1.0
    ncell = np.maximum(np.floor(box / side).astype(np.int64), 1)
    if not n or np.any(ncell[periodic] < 2) or n > INSERTION_CROWD * np.prod(ncell):
        return None
    side = box / ncell
    y_low, y_span = (wall_radius, box[1] - 2.0 * wall_radius) if walls else (np.zeros(n), np.full(n, box[1]))
    order = np.argsort(-radius, kind="stable")
    x = np.empty((n, 3))
    capacity = 8
    # single precision: the start only needs to be even, the sweeps that follow are exact
    slots = np.empty((int(np.prod(ncell)), capacity, 4), dtype=np.float32)
    counts = np.zeros(int(np.prod(ncell)), dtype=np.int32)
    done, c, drawn = 0, 0, 0
    candidates = np.zeros((0, 3))
    while done < n:
        done, c, full = insert_sequentially(candidates, c, order, done, radius, y_low, y_span, box, periodic, side,
                                            ncell, slots, counts, x)
        if full:       # room for twice as many per cell, the placed ones copied over
            grown = np.empty((slots.shape[0], 2 * capacity, 4), dtype=np.float32)
            grown[:, :capacity] = slots
            slots, capacity = grown, 2 * capacity
        elif done < n:
            if drawn > INSERTION_DRAWS * n:      # saturated: no room left at this size
                return None
            candidates, c = rng.uniform(0.0, 1.0, (max(n, 1024), 3)), 0
            drawn += len(candidates)
    return x


@kernel
def fast_movers(x, x_built, limit):
    """The particles (ascending) that moved at least `limit` since x_built."""
    out = np.empty(x.shape[0], dtype=np.int64)
    count = 0
    limit2 = limit * limit
    for i in range(x.shape[0]):
        d2 = (x[i, 0] - x_built[i, 0]) ** 2 + (x[i, 1] - x_built[i, 1]) ** 2 + (x[i, 2] - x_built[i, 2]) ** 2
        out[count] = i
        count += d2 >= limit2
    return out[:count]


@inline
def _listed(a, b, code, rows, nbr_start, nbr_j, nbr_image):
    """Whether the half list holds pair (a, b) at image `code` (of x_a - x_b)."""
    if a > b:
        a, b, code = b, a, 26 - code      # the mirrored image
    if a >= rows:
        return False
    for k in range(nbr_start[a], nbr_start[a + 1]):
        if nbr_j[k] == b and nbr_image[k] == code:
            return True
    return False


@inline
def _grid_cell(p, axis, origin, extent, box, periodic, count):
    """axis_cell of coordinate p, wrapped into the box first where the axis wraps
    (positions are wrapped only at the list's builds)."""
    if periodic[axis]:
        p -= np.floor(p / box[axis]) * box[axis]
    return axis_cell(p, origin[axis], extent[axis], count)


@inline
def _stencil_cell(c, count, wraps):
    """Cell c of an axis of `count` cells, across the face where it wraps; -1 beyond a
    face that does not."""
    if 0 <= c < count:
        return c
    return c % count if wraps else -1


@kernel
def escaper_pairs(x, radius, fast, is_fast, rows, grid_start, grid_members, ncell, origin, extent, box, periodic,
                  margin, nbr_start, nbr_j, nbr_image, extra_row, extra_j, extra_image, fast_head):
    """The pairs with a particle of `fast` (is_fast flags them) whose gap is below
    `margin` now and that the half list (nbr_*, rows `rows`) lacks, into extra_*
    (row, partner, image code); returns their count (beyond the capacity: grow and
    call again), or -1 where a pair is more than one image apart (rebuild instead).
    Partners that are not fast moved less than `margin` since the list's build, so
    they are searched in the 27 cells (of the build's grid: grid_start, grid_members)
    around the fast particle's present cell (the cells are at least the list's reach
    plus its skin wide, and every wrapping axis has three or more); a fast particle's
    fast partners in the same 27 cells of their present positions, the fast ones listed
    per cell (fast_head: -1 for every cell of the grid, and left so), visited in the
    order of `fast` (testing all with all took 60 % of a call of 600)."""
    nx, ny, nz = ncell[0], ncell[1], ncell[2]
    n_fast = fast.shape[0]
    fast_cell = np.empty(n_fast, dtype=np.int64)
    fast_next = np.empty(n_fast, dtype=np.int64)
    for a in range(n_fast - 1, -1, -1):      # each cell's list ascending in a
        f = fast[a]
        cx = _grid_cell(x[f, 0], 0, origin, extent, box, periodic, nx)     # of the centre wrapped into the box
        cy = _grid_cell(x[f, 1], 1, origin, extent, box, periodic, ny)
        cz = _grid_cell(x[f, 2], 2, origin, extent, box, periodic, nz)
        c = (cz * ny + cy) * nx + cx
        fast_cell[a] = c
        fast_next[a] = fast_head[c]
        fast_head[c] = a
    count = _search_escapers(x, radius, fast, is_fast, rows, grid_start, grid_members, ncell, origin, extent, box,
                             periodic, margin, nbr_start, nbr_j, nbr_image, extra_row, extra_j, extra_image,
                             fast_head, fast_next, fast_cell)
    for a in range(n_fast):
        fast_head[fast_cell[a]] = -1
    return count


@inline
def _search_escapers(x, radius, fast, is_fast, rows, grid_start, grid_members, ncell, origin, extent, box, periodic,
                     margin, nbr_start, nbr_j, nbr_image, extra_row, extra_j, extra_image, fast_head, fast_next,
                     fast_cell):
    """escaper_pairs' search, the fast particles listed per cell (fast_head, fast_next; their
    cells fast_cell)."""
    capacity = extra_row.shape[0]
    count = 0
    nx, ny, nz = ncell[0], ncell[1], ncell[2]
    partners = np.empty(fast.shape[0], dtype=np.int64)
    for a in range(fast.shape[0]):
        f = fast[a]
        cx, cy, cz = fast_cell[a] % nx, (fast_cell[a] // nx) % ny, fast_cell[a] // (nx * ny)
        n_partners = 0
        for dz in range(-1, 2):
            kz = _stencil_cell(cz + dz, nz, periodic[2])
            if kz < 0:
                continue
            for dy in range(-1, 2):
                ky = _stencil_cell(cy + dy, ny, periodic[1])
                if ky < 0:
                    continue
                for dx in range(-1, 2):
                    kx = _stencil_cell(cx + dx, nx, periodic[0])
                    if kx < 0:
                        continue
                    c = (kz * ny + ky) * nx + kx
                    for k in range(grid_start[c], grid_start[c + 1]):
                        j = grid_members[k]
                        if is_fast[j]:
                            continue
                        count = _add_near_pair(f, j, x, radius, box, periodic, margin, rows, nbr_start, nbr_j,
                                               nbr_image, extra_row, extra_j, extra_image, count, capacity)
                        if count < 0:
                            return -1
                    b = fast_head[c]
                    while b >= 0:
                        if b > a:
                            partners[n_partners] = b
                            n_partners += 1
                        b = fast_next[b]
        partners[:n_partners].sort()      # in the order of the all-with-all test this replaced
        for p in range(n_partners):
            count = _add_near_pair(f, fast[partners[p]], x, radius, box, periodic, margin, rows, nbr_start, nbr_j,
                                   nbr_image, extra_row, extra_j, extra_image, count, capacity)
            if count < 0:
                return -1
    return count


@inline
def _add_near_pair(i, j, x, radius, box, periodic, margin, rows, nbr_start, nbr_j, nbr_image,
                   extra_row, extra_j, extra_image, count, capacity):
    """escaper_pairs' test of one pair: appended if near and not listed; -1: too far an image."""
    dx, dy, dz, kx, ky, kz = minimum_image(x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], x[i, 2] - x[j, 2],
                                           box, periodic, 0.0)
    reach = radius[i] + radius[j] + margin
    if dx * dx + dy * dy + dz * dz >= reach * reach:
        return count
    if abs(kx) > 1.0 or abs(ky) > 1.0 or abs(kz) > 1.0:
        return -1
    code = int(kx + 1.0) + 3 * int(ky + 1.0) + 9 * int(kz + 1.0)
    if _listed(i, j, code, rows, nbr_start, nbr_j, nbr_image):
        return count
    if count < capacity:
        extra_row[count] = i
        extra_j[count] = j
        extra_image[count] = code
    return count + 1


def wrap_into_box(x, box, periodic):
    """Centres back into [0, L) along the periodic axes (before a list is built)."""
    for c in range(3):
        if periodic[c]:
            x[:, c] -= np.floor(x[:, c] / box[c]) * box[c]
            x[x[:, c] >= box[c], c] = 0.0


@kernel
def rows_in_order(order, x, radius, index, scale):
    """x, a copy of it, radius, radius * scale and index with the first len(order) rows
    taken in `order`, the rest as they are: one pass for what took six array operations."""
    n = x.shape[0]
    x_out, x_copy, r_out, scaled, index_out = np.empty((n, 3)), np.empty((n, 3)), np.empty(n), np.empty(n), \
        np.empty(n, dtype=index.dtype)
    for k in range(n):
        i = order[k] if k < order.shape[0] else k
        for c in range(3):
            x_out[k, c] = x[i, c]
            x_copy[k, c] = x[i, c]
        r_out[k] = radius[i]
        scaled[k] = radius[i] * scale
        index_out[k] = index[i]
    return x_out, x_copy, r_out, scaled, index_out


NOT_FIXED = np.zeros(0, dtype=np.bool_)
NO_LIMITS = (-np.inf, np.inf)
PACKING_SKIN = 0.5          # list skin of the packing sweeps, in largest diameters (wide: over-relaxed
                            # moves are long, and rebuilds, not sweeps, were the cost)
RELAX = 1.8                 # of each overlap per Gauss-Seidel visit (over-relaxed: half the sweeps of 1.3)
JAMMED_RELAX = 1.3          # the same near random close packing, where 1.8 diverges
INSERTION_SIZE = 0.9         # of the first stage's radii, where the start is inserted without overlaps
STAGE_TOLERANCE = 0.2       # overlaps left at the inflation stages (only the last one is held to the tolerance)


FAST_SHARE = 0.005          # moved particles an extra list may cover (of the rows, or FAST_FEWEST) ...
FAST_FEWEST = 64
EXTRA_BUDGET = 0.01         # ... and all extra lists since the build, summed (of the rows): an extra list
                            # costs ~20 us per particle (27 cells' misses), a rebuild ~0.27 us per row


class OverlapSweeps:
    """Gauss-Seidel removal of overlaps (push_apart) over a list kept valid as the
    particles move and grow. The list (skin PACKING_SKIN) holds every pair that two
    particles can close while each moves less than half of the skin left by the
    growth; the few that moved further (fast_movers: after the first stage one to seven
    of 165,000 at each of the rebuilds they forced) get their missing pairs in an extra
    list, made again before every sweep (escaper_pairs), and the whole list is rebuilt
    only once more than FAST_SHARE of the rows moved that far. A converged sweep is
    confirmed without moving (the running measure misses overlaps made after a pair's
    visit). The first `rows` particles get list rows, in cell order; the others only
    take part as partners (fixed[i]: does not move). x, radius and fixed are permuted
    together; `index` maps the current order to the order given."""

    def __init__(self, x, radius, box, periodic, walls, height, rows=None, fixed=NOT_FIXED, z_limits=NO_LIMITS):
        self.x, self.radius, self.fixed, self.z_limits = x, radius, fixed, np.asarray(z_limits, dtype=np.float64)
        self.rows = len(radius) if rows is None else rows
        self.box, self.periodic, self.walls, self.height = box, np.asarray(periodic, dtype=bool), walls, height
        self.d_max = 2.0 * float(radius.max())
        self.nlist = NeighbourList(Frame(np.zeros(3), box, self.periodic.astype(np.int64)), 1.05 * self.d_max,
                                   PACKING_SKIN * self.d_max, keep_grid=True)
        self.shift = np.empty((27, 3))
        image_shifts(box, 0.0, self.shift)
        self.index = np.arange(len(radius))
        self.x_built, self.scale_built, self.scale, self.scaled = None, 0.0, None, None
        self.pair_row = None          # the row of each listed pair (set with the list)
        # the extra list is searched in the 27 cells around a particle: each cell one image
        self.extra_possible = bool(np.all((self.nlist.ncell >= 3) | ~self.periodic))
        self.extra = (np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int8))
        self.n_extra = 0
        self.is_fast = np.zeros(len(radius), dtype=np.bool_)
        self.fast_head = None            # escaper_pairs' heads per cell, made with the first extra list
        self.rebuilds = self.extra_lists = 0     # how the list was kept valid (diagnostics)
        self.extra_since_build = 0               # particles the extra lists since the build covered, summed

    def _ensure_list(self, scale):
        if self.scale != scale:
            self.scale, self.scaled = scale, self.radius * scale
        self.n_extra = 0
        if self.x_built is not None:
            limit = 0.5 * (self.nlist.skin - (scale - self.scale_built) * self.d_max)
            if limit > 0.0:
                fast = fast_movers(self.x, self.x_built, limit)
                if not len(fast):
                    return
                self.extra_since_build += len(fast)
                if (self.extra_possible and len(fast) <= max(FAST_FEWEST, FAST_SHARE * self.rows)
                        and self.extra_since_build <= max(FAST_FEWEST, EXTRA_BUDGET * self.rows)
                        and self._extra_pairs(fast, limit)):
                    return
        wrap_into_box(self.x, self.box, self.periodic)
        order = self.nlist.sort_order(self.x, self.rows)
        self.x, self.x_built, self.radius, self.scaled, self.index = rows_in_order(order, self.x, self.radius,
                                                                                 self.index, scale)
        if self.fixed.shape[0]:
            self.fixed = np.concatenate([self.fixed[order], self.fixed[self.rows:]])
        self.nlist.build(self.x, self.scaled, self.rows, self.box, 0.0)
        self.pair_row = pair_rows(self.nlist.start)
        self.scale_built = scale
        self.rebuilds += 1
        self.extra_since_build = 0

    def _extra_pairs(self, fast, limit):
        """The extra list for `fast` (escaper_pairs, margin `limit`); False: rebuild."""
        nl = self.nlist
        _, grid_start, grid_members = nl.grid
        self.is_fast[fast] = True
        if self.fast_head is None:
            self.fast_head = np.full(int(np.prod(nl.ncell)), -1, dtype=np.int64)
        try:
            while True:
                row, partner, image = self.extra
                found = escaper_pairs(self.x, self.scaled, fast, self.is_fast, self.rows, grid_start, grid_members,
                                      nl.ncell, nl.frame.origin, nl.frame.extent, self.box, nl.frame.periodic, limit,
                                      nl.start, nl.partners, nl.images, row, partner, image, self.fast_head)
                if found <= len(row):
                    break
                size = 2 * found + 64
                self.extra = (np.zeros(size, dtype=np.int32), np.zeros(size, dtype=np.int64),
                              np.zeros(size, dtype=np.int8))
        finally:
            self.is_fast[fast] = False
        if found < 0:
            return False
        self.n_extra = found
        self.extra_lists += 1
        return True

    def _push(self, relax):
        worst = push_apart(self.x, self.scaled, self.pair_row, self.nlist.partners, self.nlist.images,
                           self.nlist.n_pairs, self.shift, self.walls, self.height, relax, self.fixed, self.z_limits)
        if self.n_extra:
            row, partner, image = self.extra
            worst = max(worst, push_apart(self.x, self.scaled, row, partner, image, self.n_extra, self.shift,
                                          self.walls, self.height, relax, self.fixed, self.z_limits))
        if self.walls:            # the planes are held to the tolerance like the pairs
            worst = max(worst, push_off_walls(self.x, self.scaled, self.rows, self.height, relax > 0.0, self.fixed))
        return worst

    def sweep(self, scale, count, tol, relax=RELAX, confirm=True):
        """Up to `count` sweeps with the radii times `scale`, until the largest overlap
        (relative to the smaller diameter) is below `tol`; returns it. confirm=False:
        the running measure is taken as it is (a stage the next one goes on from)."""
        worst = np.inf
        for _ in range(count):
            self._ensure_list(scale)
            worst = self._push(relax)
            if worst < tol:
                if not confirm:
                    break
                self._ensure_list(scale)
                worst = self._push(0.0)
                if worst < tol:
                    break
        return worst


def random_packing(diameters, box_lengths, walls, tolerance, rng, stages=10):
    """Positions for spheres of the given diameters with overlaps below `tolerance`.

    1. Insert at phi = 0.25 (one by one without overlaps at INSERTION_SIZE of that
       size, sequential_insertion) and inflate in stages, removing overlaps after each
       (fast up to phi ~ 0.6 for monodisperse spheres).
    2. Near random close packing that jams (phi_J ~ 0.634 for a quench), so then
       over-inflate by 5 % and shrink back slowly while pushing (the force-biased
       scheme of Moscinski and Bargiel), which reaches phi = 0.64.
    """
    box = np.asarray(box_lengths, dtype=np.float64)
    n = len(diameters)
    radius = 0.5 * np.asarray(diameters, dtype=np.float64)
    phi = np.sum(np.pi / 6 * diameters ** 3) / np.prod(box)
    start_scale = min(1.0, (0.25 / phi) ** (1.0 / 3.0))
    # inserted one by one without overlaps at INSERTION_SIZE of the first stage's size:
    # the stages then start from an even bed (uniform draws overlap at random, and their
    # first stage alone took a fifth of the sweeps and a third of the list builds)
    x = sequential_insertion(INSERTION_SIZE * start_scale * radius, radius, box, walls, rng)
    if x is None:
        x = rng.uniform(0.0, 1.0, (n, 3)) * box
        if walls:
            x[:, 1] = radius + rng.uniform(0.0, 1.0, n) * (box[1] - 2 * radius)
    sweeps = OverlapSweeps(x, radius, box, [True, not walls, True], walls, box[1])
    sweep = sweeps.sweep

    scales = np.linspace(start_scale, 1.0, stages) if start_scale < 1.0 else np.array([1.0])
    for scale in scales[:-1]:           # only the last stage's overlaps are held to a tolerance
        sweep(scale, 500, max(tolerance, STAGE_TOLERANCE), confirm=False)
    worst = sweep(1.0, 2000, tolerance)
    if worst >= tolerance:
        # near jamming over-relaxation beyond JAMMED_RELAX diverges (an over-inflated bed is jammed)
        sweep(1.05, 2000, 1e-3, relax=JAMMED_RELAX)
        for scale in np.linspace(1.05, 1.0, 400):
            sweep(scale, 50, 0.0, relax=JAMMED_RELAX)
            worst = sweep(1.0, 1, tolerance, relax=0.0)   # measure only
            if worst < tolerance:
                break
    if worst >= tolerance:
        raise SceneError("particles.volume_fraction", round(float(phi), 4),
                         f"random packing reached overlaps of {worst:.2g} d, above particles.overlap_tolerance = {tolerance}; "
                         "lower the volume fraction or raise the tolerance")
    wrap_into_box(sweeps.x, box, sweeps.periodic)
    return sweeps.x, sweeps.radius


def lattice_positions(diameters, box_lengths, walls, seed, z_range=None):
    """Simple-cubic sites filling the box. With more sites than particles, each z plane
    of sites gets an equal share of the particles (floor((k+1) n / planes) - floor(k n /
    planes)) on sites drawn from its own stream ([seed, 3, k]), so a rank builds only
    the planes in z_range = (lo, hi) (None: all) and the state is the same for any
    number of ranks. Returns x, ids (plane by plane), and the id range of every plane
    (the velocities are drawn per plane from these)."""
    box = np.asarray(box_lengths, dtype=np.float64)
    n = len(diameters)
    d_max = float(np.max(diameters))
    span = box.copy()
    if walls:
        span[1] -= d_max
    per_axis = np.maximum(1, np.floor(span / d_max).astype(int))
    if np.prod(per_axis) < n:
        raise SceneError("particles.arrangement", "lattice",
                         f"{np.prod(per_axis)} lattice sites of spacing d_max fit, {n} needed; use 'random'")
    # as many sites per axis as needed, spread evenly
    counts = per_axis.copy()
    while True:
        shrunk = False
        for a in np.argsort(-counts):
            trial = counts.copy()
            trial[a] -= 1
            if trial[a] >= 1 and np.prod(trial) >= n:
                counts = trial
                shrunk = True
                break
        if not shrunk:
            break
    axes = []
    for a in range(3):
        spacing = span[a] / counts[a]
        first = (0.5 * d_max if (walls and a == 1) else 0.0) + 0.5 * spacing
        axes.append(first + spacing * np.arange(counts[a]))
    planes = int(counts[2])
    ranges = (np.arange(planes + 1, dtype=np.int64) * n) // planes
    plane_sites = np.stack(np.meshgrid(axes[0], axes[1], indexing="ij"), axis=-1).reshape(-1, 2)
    lo, hi = (-np.inf, np.inf) if z_range is None else z_range
    xs, ids = [], []
    for k in range(planes):
        z = axes[2][k]
        if not lo <= z < hi:
            continue
        want = int(ranges[k + 1] - ranges[k])
        pick = plane_sites if want == len(plane_sites) else plane_sites[
            np.sort(np.random.default_rng([seed, 3, k]).choice(len(plane_sites), size=want, replace=False))]
        xs.append(np.column_stack([pick, np.full(want, z)]))
        ids.append(ranges[k] + np.arange(want, dtype=np.int64))
    if not xs:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), ranges
    return np.concatenate(xs), np.concatenate(ids), ranges


# ----- start states built block by block (the blocks shared among the ranks, or those of one slab)
BLOCK_THICKNESS = 16.0   # generation blocks along z, at least this many largest diameters thick
INTERFACE_REACH = 3.0    # particles within this (largest diameters) of a block face move to heal it
# (faces of 100 x 100 d, four of them: 3 d healed in 0.85x the time of 4 d, 5 d in 1.05x, 2.5 d
# like 3 d; the seam's layer 0.94 of the mean against 0.915 with 4 d; reach + reach + context <=
# BLOCK_THICKNESS keeps the faces of a block independent of each other, so each is healed from
# its two blocks alone)
INTERFACE_CONTEXT = 1.0  # and those up to this much further hold still around them
HEAL_RELAX = 1.8         # over-relaxation of the face healing: a layer between held ones converges like
# an elliptic problem, 7x fewer sweeps than at RELAX for monodisperse beds (1.9 was erratic, measured)


def block_faces(length_z, d_max):
    """z faces of the generation blocks: a function of the box and the sizes only, so
    the start state does not depend on how many ranks build it."""
    count = max(1, int(length_z // (BLOCK_THICKNESS * d_max)))
    return np.linspace(0.0, length_z, count + 1)


def block_ranges(diameters, faces):
    """Contiguous ranges of the drawn sizes per block, so each block holds the solid
    volume of its share of the box (the volume fraction is the same in every block)."""
    solid = np.cumsum(np.asarray(diameters, dtype=np.float64) ** 3)
    cuts = np.searchsorted(solid, faces[1:-1] / faces[-1] * solid[-1])
    return np.concatenate(([0], cuts, [len(diameters)])).astype(np.int64)


def _heal_interface(lower, upper, face, box, walls, d_max, tolerance):
    """Remove the overlaps across one block face: `lower` and `upper` are (x, radius) of
    the blocks below and above it (each packed periodic in z on its own, so they do not
    fit each other), or of their layers within INTERFACE_REACH + INTERFACE_CONTEXT of it
    (the same result: only those are read). Particles within INTERFACE_REACH of the face
    move, those within the context beyond hold still, by the same sweeps as the packing;
    x are changed in place. Depends on these two blocks only: the same on every rank."""
    reach, depth = INTERFACE_REACH * d_max, (INTERFACE_REACH + INTERFACE_CONTEXT) * d_max
    below = np.nonzero(lower[0][:, 2] > face - depth)[0]
    above = np.nonzero(upper[0][:, 2] < face + depth)[0]
    x = np.concatenate([lower[0][below], upper[0][above]])
    radius = np.concatenate([lower[1][below], upper[1][above]])
    fixed = np.abs(x[:, 2] - face) > reach
    first = np.concatenate([np.nonzero(~fixed)[0], np.nonzero(fixed)[0]])     # the moving ones first:
    x, radius, fixed = x[first], radius[first], fixed[first]                  # only they get list rows
    origin = face - depth - d_max
    x[:, 2] -= origin
    local = np.array([box[0], box[1], 4.0 * (depth + d_max)])      # no wrap in z: the pairs span < half of it
    # the moving ones stay within reach of the face: a particle over-relaxed through the held
    # layer would land on particles this healing does not see (measured at 1e6 without the limit)
    sweeps = OverlapSweeps(x, radius, local, [True, not walls, False], walls, box[1],
                           rows=int(np.count_nonzero(~fixed)), fixed=fixed,
                           z_limits=(face - reach - origin, face + reach - origin))
    worst = sweeps.sweep(1.0, 4000, tolerance, relax=HEAL_RELAX)
    if worst >= tolerance:
        raise SceneError("particles.volume_fraction", None,
                         f"the packing blocks could not be joined at z = {face:.4g} (overlaps {worst:.2g} d); "
                         "lower the volume fraction or raise particles.overlap_tolerance")
    back = np.empty_like(sweeps.x)
    back[first[sweeps.index]] = sweeps.x
    back[:, 2] += origin
    lower[0][below] = back[:len(below)]
    upper[0][above] = back[len(below):]


class PackingBlocks:
    """The generation blocks of a random packing along z (block_faces) and the steps that
    make it, each depending on its own blocks alone, so that any process, or any rank
    of many sharing the blocks (decomposition's packed_in_blocks), gets the same
    particles:
    - pack(b): block b packs its own contiguous range of the sizes (block_ranges) from its
      own stream of the seed, periodic in z over its thickness;
    - face k (1..count) at faces[k] joins block k - 1 below to block k % count above (the
      last, z = Lz, is periodic: block 0 seen one box up); upper_rows / lower_rows pick
      a block's layer that the face's healing reads (within INTERFACE_REACH +
      INTERFACE_CONTEXT of it), heal(k, lower, upper) heals the face on those two layers
      in place. The faces of a block are independent (reach + reach + context <=
      BLOCK_THICKNESS), so they may be healed in any order;
    - joined(blocks, lo, hi): the particles of the blocks given that end in lo <= z < hi."""

    def __init__(self, diameters, box_lengths, walls, tolerance, seed):
        self.box = np.asarray(box_lengths, dtype=np.float64)
        self.diameters = np.asarray(diameters, dtype=np.float64)
        self.walls, self.tolerance, self.seed = walls, tolerance, seed
        self.d_max = float(self.diameters.max())
        self.faces = block_faces(self.box[2], self.d_max)
        self.count = len(self.faces) - 1
        self.ranges = block_ranges(self.diameters, self.faces)
        self.depth = (INTERFACE_REACH + INTERFACE_CONTEXT) * self.d_max
        self.margin = INTERFACE_REACH * self.d_max + self.d_max    # how far a healed particle can end up outside

    def centre(self, b):
        return 0.5 * (self.faces[b] + self.faces[b + 1])

    def wanted(self, b, lo, hi):
        """Whether block b can hold particles that end in lo <= z < hi."""
        a, c = self.faces[b] - self.margin, self.faces[b + 1] + self.margin
        length = self.box[2]
        return any(a < hi + shift and c > lo + shift for shift in (-length, 0.0, length))

    def pack(self, b):
        """(x, radius, ids) of block b, packed on its own."""
        rng = np.random.default_rng([self.seed, 1, b])
        first, end = self.ranges[b], self.ranges[b + 1]
        x, radius = random_packing(self.diameters[first:end],
                                   [self.box[0], self.box[1], self.faces[b + 1] - self.faces[b]],
                                   self.walls, self.tolerance, rng)
        x[:, 2] += self.faces[b]
        return x, radius, first + np.arange(end - first, dtype=np.int64)

    def _lift(self, k):
        return self.box[2] if k == self.count else 0.0

    def lower_rows(self, block, k):
        """Rows of block k - 1 (x, radius, ids) that the healing of face k reads."""
        return np.nonzero(block[0][:, 2] > self.faces[k] - self.depth)[0]

    def upper_rows(self, block, k):
        """Rows of block k % count that the healing of face k reads."""
        return np.nonzero(block[0][:, 2] + self._lift(k) < self.faces[k] + self.depth)[0]

    def heal(self, k, lower, upper):
        """Heal face k on the layers lower = (x, radius) of block k - 1's lower_rows and
        upper = (x, radius) of block k % count's upper_rows (x changed in place)."""
        lift = self._lift(k)
        upper[0][:, 2] += lift
        _heal_interface(lower, upper, self.faces[k], self.box, self.walls, self.d_max, self.tolerance)
        upper[0][:, 2] -= lift

    def heal_blocks(self, k, lower, upper):
        """Heal face k between the whole blocks lower (k - 1) and upper (k % count)."""
        below, above = self.lower_rows(lower, k), self.upper_rows(upper, k)
        lower_layer, upper_layer = (lower[0][below], lower[1][below]), (upper[0][above], upper[1][above])
        self.heal(k, lower_layer, upper_layer)
        lower[0][below], upper[0][above] = lower_layer[0], upper_layer[0]

    def joined(self, blocks, lo, hi):
        """x, radius, ids of the blocks {b: (x, radius, ids)} (in block order, so ids
        ascending) wrapped into the box, of those ending in lo <= z < hi."""
        if not blocks:
            return np.zeros((0, 3)), np.zeros(0), np.zeros(0, dtype=np.int64)
        x = np.concatenate([blocks[b][0] for b in sorted(blocks)])
        radius = np.concatenate([blocks[b][1] for b in sorted(blocks)])
        ids = np.concatenate([blocks[b][2] for b in sorted(blocks)])
        x[:, 2] -= np.floor(x[:, 2] / self.box[2]) * self.box[2]
        keep = (x[:, 2] >= lo) & (x[:, 2] < hi)
        return x[keep], radius[keep], ids[keep]


def blocked_packing(diameters, box_lengths, walls, tolerance, seed, z_range=None):
    """A random packing built in blocks along z (PackingBlocks): every block packed on
    its own, then every face between two blocks healed. z_range = (lo, hi): only the
    blocks that can hold particles ending in lo <= z < hi are built, and only those
    particles are returned, so a process holds O(N/K + two blocks); None: the whole box.
    Returns x, radius, ids; the same particles, ids and positions whatever z_range cuts
    them into (and as ranks sharing the blocks get: decomposition's packed_in_blocks)."""
    job = PackingBlocks(diameters, box_lengths, walls, tolerance, seed)
    lo, hi = (0.0, job.box[2]) if z_range is None else z_range
    blocks = {b: job.pack(b) for b in range(job.count) if job.wanted(b, lo, hi)}
    if job.count > 1:
        for b in sorted(blocks):
            if (b + 1) % job.count in blocks:
                job.heal_blocks(b + 1, blocks[b], blocks[(b + 1) % job.count])
    return job.joined(blocks, lo, hi)
