"""Boxes as data plus two inlined functions: a minimum-image displacement that knows
the Lees-Edwards offset, and a wrap that also shifts the velocity.

Periodic, Lees-Edwards and wall boxes share one mould (JAX-MD's space.periodic):
    box = (Lx, Ly, Lz)   periodic_y: False for walls   offset, vshift: the shear image
Shear x, gradient y, vorticity z. The image above y = Ly is displaced by
+offset = gamma Ly t (mod Lx) in x and moves faster by vshift = gamma Ly.
"""
import math

import numpy as np

from .jit import inline, kernel


class Box:
    def __init__(self, lengths, boundary, shear_rate=0.0, wall_velocity=0.0):
        self.lengths = np.asarray(lengths, dtype=np.float64)
        self.boundary = boundary
        self.periodic_y = boundary != "walls"
        self.periodic = np.array([1, int(self.periodic_y), 1], dtype=np.int64)
        self.shear_rate = shear_rate if boundary == "lees_edwards" else 0.0
        self.vshift = self.shear_rate * self.lengths[1]
        self.wall_velocity = wall_velocity if boundary == "walls" else 0.0
        self.strain_offset = 0.0   # accumulated gamma Ly t, not reduced (for the rebuild check)

    @property
    def offset(self):
        """The image displacement reduced to [-Lx/2, Lx/2): then every pair image has
        kx in {-1, 0, 1} (see minimum_image)."""
        length = self.lengths[0]
        return self.strain_offset - length * math.floor(self.strain_offset / length + 0.5)

    def advance(self, dt):
        self.strain_offset += self.vshift * dt

    @property
    def volume(self):
        return float(np.prod(self.lengths))

    def streaming_velocity(self, y):
        """Imposed profile vx = gamma (y - Ly/2) (walls: -U at y=0 to +U at y=H)."""
        gamma = self.shear_rate if self.boundary == "lees_edwards" else 2.0 * self.wall_velocity / self.lengths[1]
        return gamma * (y - 0.5 * self.lengths[1])


@inline
def minimum_image(dx, dy, dz, box, periodic, offset):
    """Displacement x_i - x_j to the nearest image of j, which sits at
    x_j + (kx Lx + ky offset, ky Ly, kz Lz); returns (dx, dy, dz, kx, ky, kz).
    ky is also the velocity image: v_j + (ky vshift, 0, 0). `periodic` flags the
    axes that wrap here (a rank's slab axis does not: its ghosts are images)."""
    ky = 0.0
    if periodic[1]:
        ky = np.rint(dy / box[1])
        dy -= ky * box[1]
        dx -= ky * offset
    kx = 0.0
    if periodic[0]:
        kx = np.rint(dx / box[0])
        dx -= kx * box[0]
    kz = 0.0
    if periodic[2]:
        kz = np.rint(dz / box[2])
        dz -= kz * box[2]
    return dx, dy, dz, kx, ky, kz


@inline
def image_shifts(box, offset, table):
    """table[code] = the displacement of image `code` (see minimum_image); the image
    (kx, ky, kz) in {-1, 0, 1}^3 has code (kx + 1) + 3 (ky + 1) + 9 (kz + 1)."""
    for code in range(27):
        kx = code % 3 - 1
        ky = (code // 3) % 3 - 1
        kz = code // 9 - 1
        table[code, 0] = kx * box[0] + ky * offset
        table[code, 1] = ky * box[1]
        table[code, 2] = kz * box[2]


@inline
def wrap_particle(x, v, i, box, periodic_y, offset, vshift):
    """Put particle i back into [0, L); crossing y in a sheared box shifts x and vx."""
    if periodic_y:
        while x[i, 1] >= box[1]:
            x[i, 1] -= box[1]
            x[i, 0] -= offset
            v[i, 0] -= vshift
        while x[i, 1] < 0.0:
            x[i, 1] += box[1]
            x[i, 0] += offset
            v[i, 0] += vshift
    for a in (0, 2):
        if x[i, a] >= box[a]:
            x[i, a] -= box[a] * np.floor(x[i, a] / box[a])
        elif x[i, a] < 0.0:
            x[i, a] -= box[a] * np.floor(x[i, a] / box[a])
            if x[i, a] >= box[a]:   # -tiny + L rounds to L
                x[i, a] = 0.0


@kernel
def wrap_all(x, v, box, periodic_y, offset, vshift):
    for i in range(x.shape[0]):
        wrap_particle(x, v, i, box, periodic_y, offset, vshift)
