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
def kick_drift(x, v, omega, force, torque, mass, inertia, n_owned, dt, kick_dt, disp, disp_then, stream_rate, y_mid):
    """Half kick and full drift. Positions are wrapped into the box only at rebuilds,
    so the pair images stored in the neighbour list stay valid in between. kick_dt:
    dt / 2, or dt when the previous step left its closing half-kick to this one (the
    two half-kicks of unobserved steps in one pass over the arrays: Simulation.step).

    disp accumulates each particle's displacement relative to the streaming flow
    vx = stream_rate (y - y_mid) since the last rebuild; returns the largest squared one,
    the largest squared difference to disp_then (disp when the contacts' near list was
    made: a copy read, where a second accumulator cost a write stream too, 12 us of 71
    per step on the peers' scene) and the sum of the first.
    Neighbours drift apart affinely by at most stream_rate |dy| dt, which the
    rebuild check adds separately, so sheared boxes rebuild far less often.

    The sum is the health guard's probe, free of charge: a non-finite position,
    velocity or force (through the displacement) makes it non-finite. The caller tests
    it outside this kernel, where fastmath cannot assume it finite, and a max would
    drop a NaN where a sum keeps it (a non-finite force shows in the velocity it gave).

    Leaves force and torque zero behind the kick, for the next force pass to add to
    (their lines are in cache here: a clearing pass of their own took 15-40 us)."""
    worst = worst_near = 0.0
    probe = 0.0
    for i in range(n_owned):
        _half_kick(v, omega, force, torque, mass, inertia, i, kick_dt)
        for c in range(3):
            force[i, c] = 0.0
            torque[i, c] = 0.0
        for c in range(3):
            step = dt * v[i, c]
            x[i, c] += step
            disp[i, c] += step
        disp[i, 0] -= dt * stream_rate * (x[i, 1] - y_mid)
        d2 = disp[i, 0] ** 2 + disp[i, 1] ** 2 + disp[i, 2] ** 2
        worst = max(worst, d2)
        e0, e1, e2 = disp[i, 0] - disp_then[i, 0], disp[i, 1] - disp_then[i, 1], disp[i, 2] - disp_then[i, 2]
        worst_near = max(worst_near, e0 * e0 + e1 * e1 + e2 * e2)
        probe += d2
    return worst, worst_near, probe


@kernel
def kick(v, omega, force, torque, mass, inertia, n_owned, dt):
    for i in range(n_owned):
        _half_kick(v, omega, force, torque, mass, inertia, i, 0.5 * dt)
