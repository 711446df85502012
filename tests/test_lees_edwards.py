"""Lees-Edwards images: the crossing rule and the developed linear velocity profile."""
import numpy as np

from conftest import simulation

D = 1e-3


def _tables(**particles):
    return {"particles": {"diameter": D, "density": 2500.0, "seed": 2, **particles},
            "box": {"boundary": "lees_edwards", "size_in_diameters": [8, 8, 8]},
            "shear": {"rate": 10.0, "gdot_star": 0.01, "initial_profile": False},
            "contact": {"restitution": 0.9, "friction": 0.5},
            "output": {"profile_bins": 8, "series_interval": 50}}


def test_crossing_y_shifts_x_by_offset_and_vx_by_gamma_ly():
    tables = _tables(count=1, arrangement="lattice")
    L = 8 * D
    dt = simulation(tables).dt
    # one step to make the offset non-zero, the second crosses y = Ly
    sim = simulation(tables, x=[[0.3 * L, L - 1.5 * 0.05 * dt, 0.5 * L]], v=[[0.01, 0.05, 0.0]], radius=[0.5 * D])
    sim.step()
    assert sim.state.x[0, 1] < L
    offset_before = sim.box.offset
    x0, v0 = sim.state.x[0].copy(), sim.state.v[0].copy()
    sim.step()
    _, x1, v1, _, _ = sim.wrapped_owned()
    x1, v1 = x1[0], v1[0]
    offset = sim.box.offset
    assert offset > offset_before > 0
    assert x1[1] < 0.01 * L                        # it re-entered at the bottom
    expected_x = (x0[0] + v0[0] * sim.dt - offset) % L
    assert abs(x1[0] - expected_x) < 1e-12 * L
    assert abs(v1[0] - (v0[0] - 10.0 * L)) < 1e-12
    assert abs(offset - (10.0 * L * sim.time) % L) < 1e-12 * L   # small: no reduction yet
    # and back down again: the reverse shift
    sim.state.v[0, 1] = -0.5
    for _ in range(3):
        sim.step()
    _, x2, v2, _, _ = sim.wrapped_owned()
    assert x2[0, 1] > 0.5 * L
    assert abs(v2[0, 0] - v0[0]) < 1e-12


def test_sheared_box_develops_linear_profile_with_slope_gamma():
    sim = simulation(_tables(volume_fraction=0.55))
    steps_per_strain = int(1.0 / (10.0 * sim.dt))
    sim.run(2 * steps_per_strain)                  # start-up from rest
    # one strain unit of this 538-particle box carries ~4 % noise on the slope; 4 units ~2 %
    profiles = []
    for _ in range(160):
        sim.run(steps_per_strain // 40)
        profiles.append(sim.sample()["velocity_profile"])
    profile = np.mean(profiles, axis=0)
    L = 8 * D
    centres = (np.arange(8) + 0.5) * L / 8
    slope, intercept = np.polyfit(centres, profile, 1)
    assert abs(slope / 10.0 - 1.0) < 0.05
    residual = profile - (slope * centres + intercept)
    assert np.max(np.abs(residual)) < 0.1 * 10.0 * L / 2
