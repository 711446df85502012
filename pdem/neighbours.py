"""Half neighbour lists (CSR: row i holds partners j > i) on a cell grid with a skin.

Particles are sorted by cell at every rebuild, so a cell is a contiguous index
range and the force loop walks memory in order. A pair enters the list when its
gap is below the skin: |x_i - x_j| < r_i + r_j + skin. The list stays valid
until 2 max|displacement| + |change of the Lees-Edwards offset| exceeds the skin.
"""
import numpy as np

from .box import minimum_image
from .jit import kernel


def cell_counts(box_lengths, cell_size):
    return np.maximum(1, np.floor(np.asarray(box_lengths) / cell_size)).astype(np.int64)


@kernel
def cell_index(x, box, ncell):
    """Linear cell index per particle, x fastest: (cz * ny + cy) * nx + cx."""
    n = x.shape[0]
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        c = np.empty(3, dtype=np.int64)
        for a in range(3):
            k = int(np.floor(x[i, a] / box[a] * ncell[a]))
            c[a] = min(max(k, 0), ncell[a] - 1)
        out[i] = (c[2] * ncell[1] + c[1]) * ncell[0] + c[0]
    return out


@kernel
def cell_starts(sorted_cells, n_cells):
    start = np.zeros(n_cells + 1, dtype=np.int64)
    for c in sorted_cells:
        start[c + 1] += 1
    for c in range(n_cells):
        start[c + 1] += start[c]
    return start


@kernel
def build_half_list(x, radius, skin, cell_of, cell_start, ncell, box, periodic_y, offset,
                    nbr_start, nbr_j, nbr_image):
    """Fill nbr_start (n+1) and nbr_j for particles sorted by cell; returns the number
    of pairs found. If that exceeds len(nbr_j) the list is incomplete and the caller
    grows nbr_j and retries."""
    n = x.shape[0]
    capacity = nbr_j.shape[0]
    nx, ny, nz = ncell[0], ncell[1], ncell[2]
    csx = box[0] / nx
    stencil = np.empty(36, dtype=np.int64)
    stencil_code = np.empty(36, dtype=np.int64)
    stencil_shift = np.empty((36, 3))
    # with enough cells every stencil cell is one image of one cell: no minimum image needed
    direct = nx >= 4 and nz >= 3 and (ny >= 3 or not periodic_y)
    count = 0
    for cell in range(nx * ny * nz):
        first, last = cell_start[cell], cell_start[cell + 1]
        if first == last:
            continue
        cx = cell % nx
        cy = (cell // nx) % ny
        cz = cell // (nx * ny)
        m = 0   # the cells to search, once per cell
        for drow in range(min(3, ny)):
            row = cy - 1 + drow
            ky = 0
            x_first = cx - 1
            x_count = min(3, nx)
            if row < 0 or row >= ny:
                if not periodic_y:
                    continue
                # across y the image is displaced by -+offset: search one more x cell
                ky = -1 if row < 0 else 1
                x_first = int(np.floor(cx - ky * offset / csx)) - 1
                x_count = min(4, nx)
                row = row % ny
            for dplane in range(min(3, nz)):
                plane_raw = cz - 1 + dplane
                plane = plane_raw % nz
                kz = (plane_raw - plane) // nz
                for dcol in range(x_count):
                    col_raw = x_first + dcol
                    col = col_raw % nx
                    kx = (col_raw - col) // nx
                    stencil[m] = (plane * ny + row) * nx + col
                    stencil_code[m] = (kx + 1) + 3 * (ky + 1) + 9 * (kz + 1)
                    stencil_shift[m, 0] = kx * box[0] + ky * offset
                    stencil_shift[m, 1] = ky * box[1]
                    stencil_shift[m, 2] = kz * box[2]
                    m += 1
        for i in range(first, last):
            nbr_start[i] = min(count, capacity)
            xi, yi, zi, ri = x[i, 0], x[i, 1], x[i, 2], radius[i]
            for s in range(m):
                other = stencil[s]
                sx, sy, sz = stencil_shift[s, 0], stencil_shift[s, 1], stencil_shift[s, 2]
                for j in range(max(cell_start[other], i + 1), cell_start[other + 1]):
                    if direct:
                        dx = xi - x[j, 0] - sx
                        dy = yi - x[j, 1] - sy
                        dz = zi - x[j, 2] - sz
                        code = stencil_code[s]
                    else:
                        dx, dy, dz, kxf, kyf, kzf = minimum_image(xi - x[j, 0], yi - x[j, 1], zi - x[j, 2],
                                                                  box, periodic_y, offset)
                        code = int(kxf + 1.0) + 3 * int(kyf + 1.0) + 9 * int(kzf + 1.0)
                    reach = ri + radius[j] + skin
                    if dx * dx + dy * dy + dz * dz < reach * reach:
                        if count < capacity:
                            nbr_j[count] = j
                            nbr_image[count] = code
                        count += 1
    nbr_start[n] = min(count, capacity)
    return count


@kernel
def brute_force_pairs(x, radius, skin, box, periodic_y, offset):
    """All pairs (i < j) within r_i + r_j + skin, O(n^2): the reference for tests."""
    n = x.shape[0]
    out = []
    for i in range(n):
        for j in range(i + 1, n):
            dx, dy, dz, _, _, _ = minimum_image(x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], x[i, 2] - x[j, 2],
                                                box, periodic_y, offset)
            reach = radius[i] + radius[j] + skin
            if dx * dx + dy * dy + dz * dz < reach * reach:
                out.append((i, j))
    return out


class NeighbourList:
    """Cell grid + half list. `build` returns the spatial sort order; the caller must
    permute every per-particle array by it before using the list."""

    def __init__(self, box_lengths, max_diameter, skin):
        self.skin = float(skin)
        self.cutoff = float(max_diameter) + self.skin
        self.ncell = cell_counts(box_lengths, self.cutoff)
        self.start = np.zeros(1, dtype=np.int64)
        self.partners = np.zeros(0, dtype=np.int64)
        self.images = np.zeros(0, dtype=np.int8)   # image code of partner j (box.image_code)
        self.builds = 0

    @property
    def n_pairs(self):
        return int(self.start[-1])

    def build(self, x, radius, box, periodic_y, offset):
        cells = cell_index(x, box, self.ncell)
        order = np.argsort(cells, kind="stable")
        sorted_cells = cells[order]
        xs, rs = x[order], radius[order]
        cell_start = cell_starts(sorted_cells, int(np.prod(self.ncell)))
        n = len(rs)
        if len(self.start) != n + 1:
            self.start = np.zeros(n + 1, dtype=np.int64)
        if len(self.partners) < 8 * n:
            self._allocate(8 * n + 16)
        while True:
            found = build_half_list(xs, rs, self.skin, sorted_cells, cell_start, self.ncell,
                                    box, periodic_y, offset, self.start, self.partners, self.images)
            if found <= len(self.partners):
                break
            self._allocate(int(1.3 * found) + 16)
        self.builds += 1
        return order

    def _allocate(self, capacity):
        self.partners = np.zeros(capacity, dtype=np.int64)
        self.images = np.zeros(capacity, dtype=np.int8)
