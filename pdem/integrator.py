"""Velocity Verlet for translation and rotation (spheres: torque-free rotation is trivial)."""
from .jit import kernel


@kernel
def kick_drift(x, v, omega, force, torque, mass, inertia, n_owned, dt, disp):
    """Half kick and full drift. Returns the largest squared displacement since the
    last neighbour rebuild. Positions are wrapped into the box only at rebuilds, so
    the pair images stored in the neighbour list stay valid in between."""
    half = 0.5 * dt
    worst = 0.0
    for i in range(n_owned):
        a = half / mass[i]
        b = half / inertia[i]
        for c in range(3):
            v[i, c] += a * force[i, c]
            omega[i, c] += b * torque[i, c]
            step = dt * v[i, c]
            x[i, c] += step
            disp[i, c] += step
        d2 = disp[i, 0] ** 2 + disp[i, 1] ** 2 + disp[i, 2] ** 2
        if d2 > worst:
            worst = d2
    return worst


@kernel
def kick(v, omega, force, torque, mass, inertia, n_owned, dt):
    half = 0.5 * dt
    for i in range(n_owned):
        a = half / mass[i]
        b = half / inertia[i]
        for c in range(3):
            v[i, c] += a * force[i, c]
            omega[i, c] += b * torque[i, c]
