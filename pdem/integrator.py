"""Velocity Verlet for translation and rotation (spheres: torque-free rotation is trivial)."""
from .jit import inline, kernel


@inline
def _half_kick(v, omega, force, torque, mass, inertia, i, half):
    a = half / mass[i]
    b = half / inertia[i]
    for c in range(3):
        v[i, c] += a * force[i, c]
        omega[i, c] += b * torque[i, c]


@kernel
def kick_drift(x, v, omega, force, torque, mass, inertia, n_owned, dt, kick_dt, disp, disp_near, stream_rate, y_mid):
    """Half kick and full drift. Positions are wrapped into the box only at rebuilds,
    so the pair images stored in the neighbour list stay valid in between. kick_dt:
    dt / 2, or dt when the previous step left its closing half-kick to this one (the
    two half-kicks of unobserved steps in one pass over the arrays: Simulation.step).

    disp accumulates each particle's displacement relative to the streaming flow
    vx = stream_rate (y - y_mid) since the last rebuild, disp_near the same since the
    contacts' near list was made; returns the largest squared one of each and the sum
    of the first.
    Neighbours drift apart affinely by at most stream_rate |dy| dt, which the
    rebuild check adds separately, so sheared boxes rebuild far less often.

    The sum is the health guard's probe, free of charge: a non-finite position,
    velocity or force (through the displacement) makes it non-finite. The caller tests
    it outside this kernel, where fastmath cannot assume it finite, and a max would
    drop a NaN where a sum keeps it."""
    worst = worst_near = 0.0
    probe = 0.0
    for i in range(n_owned):
        _half_kick(v, omega, force, torque, mass, inertia, i, kick_dt)
        for c in range(3):
            step = dt * v[i, c]
            x[i, c] += step
            disp[i, c] += step
            disp_near[i, c] += step
        affine = dt * stream_rate * (x[i, 1] - y_mid)
        disp[i, 0] -= affine
        disp_near[i, 0] -= affine
        d2 = disp[i, 0] ** 2 + disp[i, 1] ** 2 + disp[i, 2] ** 2
        worst = max(worst, d2)
        worst_near = max(worst_near, disp_near[i, 0] ** 2 + disp_near[i, 1] ** 2 + disp_near[i, 2] ** 2)
        probe += d2
    return worst, worst_near, probe


@kernel
def kick(v, omega, force, torque, mass, inertia, n_owned, dt):
    for i in range(n_owned):
        _half_kick(v, omega, force, torque, mass, inertia, i, 0.5 * dt)
