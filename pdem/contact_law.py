"""Linear spring-dashpot parameters from the restitution coefficient.

The normal force is clipped at zero (no attraction). The textbook relation
e = exp(-pi eta / (2 m_eff omega_0)) (DESIGN.md) holds for the unclipped
dashpot; with the clip the contact ends when k delta + eta d(delta)/dt = 0,
before the overlap closes, and that relation would give e = 0.902 for a
requested 0.9 and 0.550 for 0.5 (Schwager & Poeschel, Phys. Rev. E 78, 2008).
So pdem inverts the exact clipped solution instead: the measured restitution
equals the requested one, and t_co is the real duration of the force.
"""
import math

# Below this the clipped, underdamped dashpot cannot go (e -> exp(-2) as zeta -> 1).
MIN_RESTITUTION = 0.14


def clipped_collision(zeta):
    """(restitution, omega_0 * contact duration) of a clipped linear dashpot
    with damping ratio zeta = eta / (2 sqrt(k m_eff)), 0 <= zeta < 1."""
    omega = math.sqrt(1.0 - zeta * zeta)  # in units of omega_0
    beta = zeta
    theta = math.atan2(2.0 * beta * omega, omega * omega - beta * beta)
    t_c = (math.pi - theta) / omega
    e = -math.exp(-beta * t_c) * (math.cos(omega * t_c) - beta / omega * math.sin(omega * t_c))
    return e, t_c


def damping_ratio(restitution):
    """zeta such that the clipped dashpot rebounds with `restitution` (bisection;
    e(zeta) is monotone decreasing)."""
    if restitution >= 1.0:
        return 0.0
    lo, hi = 0.0, 1.0 - 1e-12
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if clipped_collision(mid)[0] > restitution:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def normal_damping(stiffness, m_eff, zeta):
    """eta_n = 2 zeta sqrt(k_n m_eff): the same zeta for every pair keeps e for all sizes."""
    return 2.0 * zeta * math.sqrt(stiffness * m_eff)


def contact_duration(stiffness, m_eff, zeta):
    """Duration of the (clipped) normal force for a pair of effective mass m_eff."""
    return clipped_collision(zeta)[1] * math.sqrt(m_eff / stiffness)
