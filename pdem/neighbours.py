"""Half neighbour lists (CSR: row i holds partners j > i) on a cell grid with a skin.

Rows are the owned particles, sorted by cell at every rebuild so the force loop
walks memory in order; partners are owned or ghost particles (ghosts follow the
owned ones, so every owned-ghost pair sits in the owned particle's row). A pair
enters the list when its gap is below the skin: |x_i - x_j| < r_i + r_j + skin,
and keeps the periodic image it was found at (box.image_shifts).

The grid covers a `Frame`: the whole box on one rank, or a rank's slab widened by
the halo along the slab axis, which then does not wrap (ghosts are the images).
"""
import numpy as np

from .box import minimum_image
from .jit import as_index, inline, kernel, trailing_zeros


class Frame:
    """The region a rank's cell grid covers: origin, extent, and which axes wrap."""

    def __init__(self, origin, extent, periodic):
        self.origin = np.asarray(origin, dtype=np.float64)
        self.extent = np.asarray(extent, dtype=np.float64)
        self.periodic = np.asarray(periodic, dtype=np.int64)

    @classmethod
    def whole_box(cls, box):
        return cls(np.zeros(3), box.lengths, box.periodic)


@inline
def axis_cell(p, origin, extent, count):
    """The cell along one axis of coordinate p (clamped into the grid)."""
    return min(max(int(np.floor((p - origin) / extent * count)), 0), count - 1)


@kernel
def cell_index(x, n, origin, extent, ncell):
    """Linear cell index of the first n particles, x fastest: (cz * ny + cy) * nx + cx."""
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        c0 = axis_cell(x[i, 0], origin[0], extent[0], ncell[0])
        c1 = axis_cell(x[i, 1], origin[1], extent[1], ncell[1])
        c2 = axis_cell(x[i, 2], origin[2], extent[2], ncell[2])
        out[i] = (c2 * ncell[1] + c1) * ncell[0] + c0
    return out


@kernel
def pair_rows(nbr_start):
    """The row of every listed pair (the force pass walks the pairs, not the rows)."""
    n = nbr_start.shape[0] - 1
    out = np.empty(nbr_start[n], dtype=np.int32)
    for i in range(n):
        for k in range(nbr_start[i], nbr_start[i + 1]):
            out[k] = i
    return out


@kernel
def cell_members(cells, n_cells):
    """Counting sort: members[start[c]:start[c+1]] are the particles of cell c."""
    start = np.zeros(n_cells + 1, dtype=np.int64)
    for c in cells:
        start[c + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    members = np.empty(cells.shape[0], dtype=np.int64)
    for i in range(cells.shape[0]):
        members[fill[cells[i]]] = i
        fill[cells[i]] += 1
    return start, members


@kernel
def _stencil(cell, ncell, periodic, box, offset, csx, run_first, run_last, code, shift):
    """The cells to search from `cell` as runs of consecutive cells along x (one
    image each: a run breaks where x wraps), each with its image code and
    displacement; returns the number of runs. Particles sorted by cell make a run
    one contiguous range of the sorted arrays, so the search walks 9 ranges, not 27
    cells. Across a sheared y face the image is displaced by -+offset: one more x cell."""
    nx, ny, nz = ncell[0], ncell[1], ncell[2]
    cx = cell % nx
    cy = (cell // nx) % ny
    cz = cell // (nx * ny)
    m = 0
    for drow in range(3 if ny >= 3 else ny):
        row = cy - 1 + drow if ny >= 3 else drow
        ky = 0
        x_first = cx - 1 if nx >= 3 else 0
        x_count = min(3, nx)
        if row < 0 or row >= ny:
            if not periodic[1]:
                continue
            ky = -1 if row < 0 else 1
            if offset != 0.0:
                x_first = int(np.floor(cx - ky * offset / csx)) - 1
                x_count = min(4, nx)
            row -= ky * ny
        for dplane in range(3 if nz >= 3 else nz):
            plane = cz - 1 + dplane if nz >= 3 else dplane
            kz = 0
            if plane < 0 or plane >= nz:
                if not periodic[2]:
                    continue
                kz = -1 if plane < 0 else 1
                plane -= kz * nz
            open_kx = 99
            for dcol in range(x_count):
                col = x_first + dcol
                kx = 0
                if col < 0 or col >= nx:
                    if not periodic[0]:
                        continue
                    kx = col // nx       # -1 or 1 whenever the direct path is used
                    col -= kx * nx
                linear = (plane * ny + row) * nx + col
                if kx == open_kx and linear == run_last[m - 1] + 1:
                    run_last[m - 1] = linear
                    continue
                open_kx = kx
                run_first[m] = linear
                run_last[m] = linear
                code[m] = (kx + 1) + 3 * (ky + 1) + 9 * (kz + 1)
                shift[m, 0] = kx * box[0] + ky * offset
                shift[m, 1] = ky * box[1]
                shift[m, 2] = kz * box[2]
                m += 1
    return m


SHORT_RUN = 8      # candidates of a run below which build_half_list appends each one (5-12 alike)


@kernel
def build_half_list(x, radius, skin, n_rows, cell_of, start, members, ncell, box, periodic, offset,
                    csx, nbr_start, nbr_j, nbr_image):
    """Fill nbr_start (n_rows+1) and nbr_j for rows 0..n_rows-1 (sorted by cell);
    returns the number of pairs found. If that exceeds len(nbr_j) the list is
    incomplete and the caller grows nbr_j and retries. Partners are searched in
    copies of x and radius sorted by cell (contiguous runs, _stencil); the pairs
    and their order are those of a cell-by-cell search. A row with room for all of
    its candidates tests a run's candidates 64 at a time in a loop of their own, each
    test a bit of one word (vector operations), and then appends the word's pairs by
    their lowest set bit: a step per pair, not per candidate (one candidate in eight
    to ten is a pair, at random). A run under SHORT_RUN candidates appends every one
    without a branch, the count advanced by the test (the word's setup costs more than
    it saves there). Against appending every candidate (the same pairs, in-process,
    interleaved): the radiation's 3 d list (~94 candidates a run) in 0.45x the time,
    the packing's (~13) in 0.81x, the DEM's (~4) in 0.94x. The copies stay one row
    per candidate: by column the radiation's list took 0.36x but the DEM's 1.04-1.10x
    (a short run read four cache lines instead of one); the tests' bytes read back as
    words stalled on store forwarding (0.50x, 0.97x)."""
    capacity = nbr_j.shape[0]
    n_all = members.shape[0]
    xs = np.empty((n_all, 4))
    cell_top = np.full(start.shape[0] - 1, -1, dtype=np.int64)   # highest index in each cell
    for k in range(n_all):
        j = members[k]
        if j > cell_top[cell_of[j]]:
            cell_top[cell_of[j]] = j
        xs[k, 0] = x[j, 0]
        xs[k, 1] = x[j, 1]
        xs[k, 2] = x[j, 2]
        xs[k, 3] = radius[j] + skin
    run_first = np.empty(36, dtype=np.int64)
    run_last = np.empty(36, dtype=np.int64)
    run_top = np.empty(36, dtype=np.int64)
    run_begin = np.empty(36, dtype=np.int64)     # the run's range of the sorted arrays
    run_end = np.empty(36, dtype=np.int64)
    code = np.empty(36, dtype=np.int64)
    shift = np.empty((36, 3))
    # with >= 3 cells (4 along x) on every wrapping axis each stencil cell is one image
    direct = ((not periodic[0] or ncell[0] >= 4) and (not periodic[1] or ncell[1] >= 3)
              and (not periodic[2] or ncell[2] >= 3))
    count = 0
    current = -1
    m = 0
    candidates = 0       # in the runs of the current cell
    for i in range(n_rows):
        nbr_start[i] = min(count, capacity)
        if cell_of[i] != current:
            current = cell_of[i]
            m = _stencil(current, ncell, periodic, box, offset, csx, run_first, run_last, code, shift)
            candidates = 0
            for s in range(m):
                run_top[s] = -1
                for c in range(run_first[s], run_last[s] + 1):
                    run_top[s] = max(run_top[s], cell_top[c])
                run_begin[s] = start[run_first[s]]
                run_end[s] = start[run_last[s] + 1]
                candidates += run_end[s] - run_begin[s]
        xi, yi, zi, ri = x[i, 0], x[i, 1], x[i, 2], radius[i]
        unchecked = direct and count + candidates <= capacity
        for s in range(m):
            if run_top[s] <= i:      # all of the run is in earlier rows: those pairs are there
                continue
            sx, sy, sz = shift[s, 0], shift[s, 1], shift[s, 2]
            if unchecked:
                image = code[s]
                row = as_index(i)
                slot = as_index(count)
                if run_end[s] - run_begin[s] < SHORT_RUN:      # every candidate written, the count advanced by the test
                    for k in range(as_index(run_begin[s]), as_index(run_end[s])):
                        j = members[k]
                        dx = xi - xs[k, 0] - sx
                        dy = yi - xs[k, 1] - sy
                        dz = zi - xs[k, 2] - sz
                        reach = ri + xs[k, 3]
                        nbr_j[slot] = j
                        nbr_image[slot] = image
                        slot += as_index((as_index(j) > row) & (dx * dx + dy * dy + dz * dz < reach * reach))
                    count = np.int64(slot)
                    continue
                for b in range(as_index(run_begin[s]), as_index(run_end[s]), as_index(64)):
                    length = min(as_index(run_end[s]) - b, as_index(64))
                    word = np.uint64(0)
                    for q in range(length):
                        dx = xi - xs[b + q, 0] - sx
                        dy = yi - xs[b + q, 1] - sy
                        dz = zi - xs[b + q, 2] - sz
                        reach = ri + xs[b + q, 3]
                        near = (as_index(members[b + q]) > row) & (dx * dx + dy * dy + dz * dz < reach * reach)
                        word |= as_index(near) << as_index(q)
                    while word:
                        nbr_j[slot] = members[b + trailing_zeros(word)]
                        nbr_image[slot] = image
                        slot += as_index(1)
                        word &= word - np.uint64(1)
                count = np.int64(slot)
                continue
            for k in range(run_begin[s], run_end[s]):
                j = members[k]
                if j <= i:
                    continue
                if direct:
                    dx = xi - xs[k, 0] - sx
                    dy = yi - xs[k, 1] - sy
                    dz = zi - xs[k, 2] - sz
                    image = code[s]
                else:
                    dx, dy, dz, kx, ky, kz = minimum_image(xi - xs[k, 0], yi - xs[k, 1], zi - xs[k, 2],
                                                           box, periodic, offset)
                    image = int(kx + 1.0) + 3 * int(ky + 1.0) + 9 * int(kz + 1.0)
                reach = ri + xs[k, 3]
                if dx * dx + dy * dy + dz * dz < reach * reach:
                    if count < capacity:
                        nbr_j[count] = j
                        nbr_image[count] = image
                    count += 1
    nbr_start[n_rows] = min(count, capacity)
    return count


@kernel
def wrapped_into_frame(x, origin, box, periodic, offset):
    """A copy of x with every centre put back into the box along the frame's periodic
    axes (crossing y displaces x by -+offset, the images' Lees-Edwards shift), and the
    box lengths each was moved by per axis: a grid counts a centre outside in its edge
    cell, which along a periodic axis is the wrong end (a centre 0.054 d past x = 0 and
    a partner 2.99 d away through the face were two cells apart and missed)."""
    out = x.copy()
    turns = np.zeros(x.shape, dtype=np.int8)       # a box or two at most (unwrap_image_codes checks)
    for i in range(x.shape[0]):
        if periodic[1]:
            t = int(np.floor((out[i, 1] - origin[1]) / box[1]))
            out[i, 1] -= t * box[1]
            out[i, 0] -= t * offset
            turns[i, 1] = t
        for a in (0, 2):
            if periodic[a]:
                t = int(np.floor((out[i, a] - origin[a]) / box[a]))
                out[i, a] -= t * box[a]
                turns[i, a] = t
    return out, turns


@kernel
def unwrap_image_codes(nbr_start, nbr_j, nbr_image, turns):
    """The image codes of a list searched in wrapped_into_frame's copy made those of
    the positions as given: along each axis k of pair (i, j) becomes k + turns_i -
    turns_j (the shift table's x part, kx L_x + ky offset, follows). Only the pairs of
    a moved centre change (digit by digit: the code is (kx + 1) + 3 (ky + 1) + 9 (kz + 1)).
    Returns False where one left {-1, 0, 1} (a centre further out than half the box)."""
    moved = np.zeros(turns.shape[0], dtype=np.bool_)
    for i in range(turns.shape[0]):
        moved[i] = turns[i, 0] != 0 or turns[i, 1] != 0 or turns[i, 2] != 0
    for i in range(nbr_start.shape[0] - 1):
        for k in range(nbr_start[i], nbr_start[i + 1]):
            j = nbr_j[k]
            if not (moved[i] or moved[j]):
                continue
            code = nbr_image[k]
            new = 0
            place = 1
            for a in range(3):
                step = code % 3 - 1 + turns[i, a] - turns[j, a]
                code //= 3
                if step < -1 or step > 1:
                    return False
                new += (step + 1) * place
                place *= 3
            nbr_image[k] = new
    return True


@kernel
def brute_force_pairs(x, radius, skin, box, periodic, offset):
    """All pairs (i < j) within r_i + r_j + skin, O(n^2): the reference for tests."""
    n = x.shape[0]
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy, dz, _, _, _ = minimum_image(x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], x[i, 2] - x[j, 2],
                                                box, periodic, offset)
            reach = radius[i] + radius[j] + skin
            if dx * dx + dy * dy + dz * dz < reach * reach:
                out.append((i, j))
    return out


class NeighbourList:
    """Cell grid + half list over a Frame. `sort_order` gives the order the owned
    particles must be permuted into before `build`."""

    def __init__(self, frame, max_diameter, skin, index_type=np.int64, keep_grid=False):
        """index_type: of the partner indices (np.int32 halves a long-reaching list
        that is used once, such as the radiation pairs of a view-factor update).
        keep_grid: keep the last build's cell grid as `grid` = (cell of each particle,
        cell starts, members by cell), for searches near the built positions."""
        self.skin = float(skin)
        self.keep_grid = keep_grid
        self.grid = None
        self.cutoff = float(max_diameter) + self.skin
        self.index_type = index_type
        self.set_frame(frame)
        self.start = np.zeros(1, dtype=np.int64)
        self.partners = np.zeros(0, dtype=index_type)
        self.images = np.zeros(0, dtype=np.int8)   # image code of partner j (box.image_shifts)
        self.builds = 0
        self.found_last, self.rows_last = 0, 0     # the room the last build needed, for its rows

    def set_frame(self, frame):
        self.frame = frame
        self.ncell = np.maximum(1, np.floor(frame.extent / self.cutoff)).astype(np.int64)

    @property
    def n_pairs(self):
        return int(self.start[-1])

    def sort_order(self, x, n_owned):
        f = self.frame
        cells = cell_index(x, n_owned, f.origin, f.extent, self.ncell)
        n_cells = int(np.prod(self.ncell))
        if n_cells > 4 * n_owned:        # a dilute bed: the counting sort would walk mostly empty cells
            return np.argsort(cells, kind="stable")
        return cell_members(cells, n_cells)[1]     # the same order: 0.9 ms against 3.4 at 166,667 rows

    def build(self, x, radius, n_owned, box_lengths, offset, unwrapped=False):
        """Rows for the first n_owned particles (already in sort_order), partners among all.
        unwrapped: the centres may have left the box since they were last wrapped (a list
        built between rebuilds: half a skin off the flow, and along x in a sheared box as
        far as the flow carries them, (L_y / 2 + skin / 2) skin / (cutoff + skin), 4.4 d
        in a box of 97 d): the cells are searched in a wrapped copy (wrapped_into_frame)
        and the image codes made those of x as given. Along an axis that is not periodic
        a centre past the end is counted in the end cell, whose search reaches a cell
        further in: no copy needed."""
        f = self.frame
        turns = None
        if unwrapped and np.any(f.periodic):
            x, turns = wrapped_into_frame(x, f.origin, box_lengths, f.periodic, offset)
        cells = cell_index(x, len(radius), f.origin, f.extent, self.ncell)
        start, members = cell_members(cells, int(np.prod(self.ncell)))
        if len(self.start) != n_owned + 1:
            self.start = np.zeros(n_owned + 1, dtype=np.int64)
        # room for what the last build found (a list freed between uses, drop_pairs, is
        # built once instead of twice: the radiation list's first pass at 8 per row overflowed),
        # at the first build for what an even bed of these spheres holds
        wanted = 8 * n_owned + 16
        if len(self.partners) == 0:
            if self.found_last:
                wanted = max(wanted, int(self.found_last * (n_owned + 1) / (self.rows_last + 1)))
            else:
                wanted = max(wanted, self.pairs_expected(radius, n_owned))
        if len(self.partners) < wanted:
            self._allocate(wanted)
        csx = f.extent[0] / self.ncell[0]
        while True:
            found = build_half_list(x, radius, self.skin, n_owned, cells, start, members, self.ncell,
                                    box_lengths, f.periodic, offset, csx, self.start, self.partners, self.images)
            if found <= len(self.partners):
                break
            self._allocate(int(1.3 * found) + 16)
        self.found_last, self.rows_last = int(1.3 * found) + 16, n_owned
        if turns is not None and not unwrap_image_codes(self.start, self.partners, self.images, turns):
            raise RuntimeError("a centre left the box by more than half of it since the last rebuild")
        self.builds += 1
        if self.keep_grid:
            self.grid = (cells, start, members)

    def pairs_expected(self, radius, n_owned):
        """Room for the pairs of n_owned rows in an even bed of `radius` over the frame:
        half the spheres within the mean reach (2 mean r + skin) of each, and 15 % more
        (a phi 0.58 bed's 3 d list held 62.75 per row, 62.6 expected; an uneven bed just
        builds twice, as every first build did)."""
        n_all = len(radius)
        volume = float(np.prod(self.frame.extent))
        if not n_all or volume <= 0.0:
            return 16
        reach = 2.0 * float(np.mean(radius)) + self.skin
        per_row = 0.5 * n_all / volume * 4.0 / 3.0 * np.pi * reach ** 3
        return int(min(1.15 * per_row, n_all) * n_owned) + 16

    def drop_pairs(self):
        """Free the pair arrays until the next build (a list used once per update)."""
        self.partners = np.zeros(0, dtype=self.index_type)
        self.images = np.zeros(0, dtype=np.int8)

    def _allocate(self, capacity):
        self.partners = np.zeros(capacity, dtype=self.index_type)
        self.images = np.zeros(capacity, dtype=np.int8)
