"""Velocity Verlet for translation and rotation (spheres: torque-free rotation is trivial)."""
import numpy as np

from .jit import inline, kernel


@inline
def _half_kick(v, omega, force, torque, mass, inertia, i, half):
    a = half / mass[i]
    b = half / inertia[i]
    for c in range(3):
        v[i, c] += a * force[i, c]
        omega[i, c] += b * torque[i, c]


_EXPONENT = 0x7FF0000000000000     # all exponent bits set: inf or NaN


@kernel
def kick_drift(x, v, omega, force, torque, mass, inertia, n_owned, dt, disp, stream_rate, y_mid,
               disp_bits, omega_bits):
    """Half kick and full drift. Positions are wrapped into the box only at rebuilds,
    so the pair images stored in the neighbour list stay valid in between.

    disp accumulates each particle's displacement relative to the streaming flow
    vx = stream_rate (y - y_mid) since the last rebuild; returns the largest squared one.
    Neighbours drift apart affinely by at most stream_rate |dy| dt, which the
    rebuild check adds separately, so sheared boxes rebuild far less often.

    The health guard rides along: a non-finite position, velocity, force (through
    the displacement) or spin makes the result inf. disp_bits and omega_bits are int64
    views of disp and omega: the exponent test on the bits survives fastmath, which
    may assume that no float is NaN."""
    worst = 0.0
    broken = False
    for i in range(n_owned):
        _half_kick(v, omega, force, torque, mass, inertia, i, 0.5 * dt)
        for c in range(3):
            step = dt * v[i, c]
            x[i, c] += step
            disp[i, c] += step
        disp[i, 0] -= dt * stream_rate * (x[i, 1] - y_mid)
        d2 = disp[i, 0] ** 2 + disp[i, 1] ** 2 + disp[i, 2] ** 2
        if d2 > worst:
            worst = d2
        for c in range(3):
            if (disp_bits[i, c] & _EXPONENT) == _EXPONENT or (omega_bits[i, c] & _EXPONENT) == _EXPONENT:
                broken = True
    if broken:
        return np.inf
    return worst


@kernel
def kick(v, omega, force, torque, mass, inertia, n_owned, dt):
    for i in range(n_owned):
        _half_kick(v, omega, force, torque, mass, inertia, i, 0.5 * dt)
