"""Binary collisions against the analytic linear spring-dashpot and rigid-sphere results."""
import numpy as np
import pytest

from pdem.contact_law import clipped_collision, damping_ratio
from conftest import simulation

R = 5e-4


def _pair_tables(e, mu=0.0, **contact):
    return {"particles": {"count": 2, "diameter": 2 * R, "density": 2500.0, "arrangement": "lattice"},
            "box": {"boundary": "periodic", "size": [0.01, 0.01, 0.01]},
            "contact": {"stiffness": 1000.0, "restitution": e, "friction": mu, **contact}}


def _crossing(t, f, k):
    """Time where f changes sign between samples k-1 and k (linear interpolation)."""
    return t[k - 1] + (t[k] - t[k - 1]) * f[k - 1] / (f[k - 1] - f[k])


@pytest.mark.parametrize("e", [0.5, 0.9, 1.0])
def test_head_on_restitution_and_duration(e):
    sim = simulation(_pair_tables(e), x=[[0.0044, 0.005, 0.005], [0.0056, 0.005, 0.005]],
                     v=[[0.1, 0, 0], [-0.1, 0, 0]], radius=[R, R])
    d = sim.scene.derived
    eta = (2.0 * sim.scene.derived.damping_ratio) * np.sqrt(sim.k_n * sim.state.mass[0] / 2)
    times, overlap, force = [], [], []
    for _ in range(int((0.0002 / 0.2 + 2 * d.t_contact) / d.dt)):
        sim.step()
        o = np.argsort(sim.state.ids)
        x, v = sim.state.x[o], sim.state.v[o]
        delta = 2 * R - (x[1, 0] - x[0, 0])
        times.append(sim.time)
        overlap.append(delta)
        force.append(sim.k_n * delta - eta * (v[1, 0] - v[0, 0]))  # unclipped normal force
    t, overlap, force = map(np.array, (times, overlap, force))
    k0 = int(np.argmax(overlap > 0))
    k1 = k0 + int(np.argmax(force[k0:] <= 0))
    duration = _crossing(t, force, k1) - _crossing(t, overlap, k0)
    o = np.argsort(sim.state.ids)
    v = sim.state.v[o]
    measured_e = -(v[0, 0] - v[1, 0]) / 0.2
    assert abs(measured_e - e) < 1e-3
    assert abs(duration / d.t_contact - 1) < 0.01
    # momentum is exchanged, never created
    assert abs(v[0, 0] + v[1, 0]) < 1e-15


def test_clipped_dashpot_inversion():
    for e in (0.2, 0.5, 0.9, 0.99, 1.0):
        assert abs(clipped_collision(damping_ratio(e))[0] - e) < 1e-12


def _wall_impact(vt, vn, mu, e, kt_ratio, eta_ratio):
    tables = {"particles": {"count": 1, "diameter": 2 * R, "density": 2500.0, "arrangement": "lattice"},
              "box": {"boundary": "walls", "size": [0.01, 0.01, 0.01]},
              "contact": {"stiffness": 1000.0, "restitution": e, "friction": mu,
                          "tangential_stiffness_ratio": kt_ratio, "tangential_damping_ratio": eta_ratio}}
    sim = simulation(tables, x=[[0.005, R + 1e-5, 0.005]], v=[[vt, -vn, 0.0]], radius=[R])
    while sim.state.v[0, 1] < 0 or sim.wall_model.n_contacts:
        sim.step()
    return sim.state.v[0].copy(), sim.state.omega[0].copy()


def test_oblique_gross_sliding_matches_rigid_sphere():
    """Sliding throughout: the tangential impulse is mu times the normal one."""
    e, mu, vn, vt = 0.9, 0.3, 0.1, 0.5
    v, w = _wall_impact(vt, vn, mu, e, 2 / 7, 2 / 7)
    assert abs(v[1] - e * vn) < 1e-3 * vn
    assert abs(v[0] - (vt - mu * (1 + e) * vn)) < 1e-3 * vt
    assert abs(w[2] * R - (-2.5 * mu * (1 + e) * vn)) < 1e-3 * vt
    # angular momentum about the contact point is conserved: I w_z - m R v_x
    assert abs(0.4 * R * w[2] - v[0] - (-vt)) < 1e-9


def test_oblique_sticking_matches_rigid_sphere():
    """With k_t/k_n = eta_t/eta_n = 2/7 the tangential and normal oscillations are the
    same ODE, so a contact with (2/7) vt/vn < mu sticks and the contact point rebounds
    with -e: v_x' = (5 - 2e)/7 v_x, R w_z' = -(5/7)(1 + e) v_x."""
    e, mu, vn, vt = 0.9, 0.5, 0.1, 0.1
    v, w = _wall_impact(vt, vn, mu, e, 2 / 7, 2 / 7)
    assert abs(v[0] - (5 - 2 * e) / 7 * vt) < 2e-3 * vt
    assert abs(R * w[2] - (-(5 / 7) * (1 + e) * vt)) < 2e-3 * vt
    # the same impact with little friction slides instead and ends with less spin
    v2, w2 = _wall_impact(vt, vn, 0.1, e, 2 / 7, 2 / 7)
    assert abs(R * w2[2] - (-2.5 * 0.1 * (1 + e) * vn)) < 2e-3 * vt


def _law_with_branches(n, delta, dv, w, meff, u, k_n, zeta2, k_t, eta_t_ratio, mu, dt):
    """The spring-dashpot law with its branches, written out (the reference): force on i,
    f_t, sliding, the new spring."""
    eta_n = zeta2 * np.sqrt(k_n * meff)
    vn = dv @ n
    fn = max(k_n * delta - eta_n * vn, 0.0)
    vt = dv - vn * n - np.cross(w, n)
    u = np.array(u, dtype=float)
    un = u @ n
    if un != 0.0:
        before = u @ u
        u = u - un * n
        after = u @ u
        if after > 0.0:
            u *= np.sqrt(before / after)
    u = u + vt * dt
    eta_t = eta_t_ratio * eta_n
    ft = -k_t * u - eta_t * vt
    sliding = ft @ ft > (mu * fn) ** 2
    if sliding:
        ft *= mu * fn / np.sqrt(ft @ ft)
        if k_t > 0.0:
            u = -(ft + eta_t * vt) / k_t
    return fn * n + ft, ft, sliding, u


@pytest.mark.parametrize("k_t", [5.0e4, 0.0])
def test_the_law_across_lanes_is_the_law_pair_by_pair(k_t):
    """pdem.contacts.contact_lanes (the force pass: the law across SIMD lanes, its
    branches as selects) and contact_force (the walls: the same law pair by pair, the
    spring in the history array) against the law with its branches written out, on
    4,000 random touching pairs: sticking and sliding, pulled apart (no normal force),
    no spring yet, springs with a normal part; force on i, n x f_t and the new spring to
    1e-12 of their scale. (A spring wholly along the normal is left out: any version
    blows its round-off residue up to its length, in a direction round-off decides.)"""
    from pdem.contacts import (IN_DVX, IN_DX, IN_MEFF, IN_RSUM, IN_UX, IN_WX, LANE_INPUTS, LANE_OUTPUTS, OUT_FX, OUT_R,
                               OUT_UX, contact_force, contact_lanes)
    rng = np.random.default_rng(11)
    m, k_n, zeta2, eta_t_ratio, mu, dt = 4000, 2.0e5, 0.1, 0.5, 0.5, 1e-4
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1)[:, None]
    r = 1.0 - 10.0 ** rng.uniform(-6.0, -2.0, m)          # overlaps 1e-6 .. 1e-2 d
    lanes = np.empty((LANE_INPUTS, m))
    lanes[IN_DX:IN_DX + 3] = (n * r[:, None]).T
    lanes[IN_RSUM] = 1.0
    lanes[IN_DVX:IN_DVX + 3] = rng.normal(0.0, 10.0, (3, m))
    lanes[IN_WX:IN_WX + 3] = rng.normal(0.0, 10.0, (3, m))
    lanes[IN_MEFF] = rng.uniform(0.2, 0.5, m)
    u = rng.normal(0.0, 1e-3, (m, 3)) * rng.choice([0.0, 1.0, 30.0], (m, 1))     # none, small, sliding
    tangent = np.cross(n[:200], rng.normal(size=(200, 3)))
    u[:200] = 1e-3 * tangent + 3e-4 * n[:200]     # a normal part (the normal turned since): rotated back
    lanes[IN_UX:IN_UX + 3] = u.T
    out = np.empty((LANE_OUTPUTS, m))
    contact_lanes(lanes, out, m, k_n, zeta2, k_t, eta_t_ratio, mu, dt)
    hist = u.copy()
    expected = [_law_with_branches(n[p], 1.0 - r[p], lanes[IN_DVX:IN_DVX + 3, p], lanes[IN_WX:IN_WX + 3, p],
                                   lanes[IN_MEFF, p], u[p], k_n, zeta2, k_t, eta_t_ratio, mu, dt) for p in range(m)]
    expected_f = np.array([e[0] for e in expected])
    expected_c = np.cross(n, np.array([e[1] for e in expected]))
    expected_u = np.array([e[3] for e in expected])
    assert 0.1 * m < sum(e[2] for e in expected) < 0.9 * m            # both regimes
    walls_f = np.empty((m, 3))
    for p in range(m):
        walls_f[p] = contact_force(*n[p], 1.0 - r[p], *lanes[IN_DVX:IN_DVX + 3, p], *lanes[IN_WX:IN_WX + 3, p],
                                   lanes[IN_MEFF, p], k_n, zeta2, k_t, eta_t_ratio, mu, dt, hist, p)[:3]
    scale_f, scale_u = np.abs(expected_f).max(), np.abs(expected_u).max()
    for f in (out[OUT_FX:OUT_FX + 3].T, walls_f):
        np.testing.assert_allclose(f, expected_f, rtol=0, atol=1e-12 * scale_f)
    c = np.cross(n, out[OUT_FX:OUT_FX + 3].T)          # the force pass's n x f
    np.testing.assert_allclose(c, expected_c, rtol=0, atol=1e-12 * scale_f)
    for new_u in (out[OUT_UX:OUT_UX + 3].T, hist):
        np.testing.assert_allclose(new_u, expected_u, rtol=0, atol=1e-12 * scale_u)
    np.testing.assert_allclose(out[OUT_R], r, rtol=1e-15)
