"""Periodic box: momentum to round-off; energy with e = 1, mu = 0 is second order in dt."""
import numpy as np

from conftest import simulation


def _gas(dt_fraction, friction=0.0, restitution=1.0, seed=5):
    tables = {"particles": {"volume_fraction": 0.3, "diameter": 1.0, "density": 1.0, "seed": seed,
                            "velocity_fluctuation": 1.0},
              "box": {"boundary": "periodic", "size_in_diameters": [7, 7, 7]},
              "shear": {"initial_profile": False},
              "contact": {"stiffness": 1e4, "restitution": restitution, "friction": friction},
              "integration": {"steps_per_contact": dt_fraction}}
    return simulation(tables)


def _energy(sim):
    row = sim.sample()
    return row["kinetic_energy_translational"] + row["kinetic_energy_rotational"] + row["elastic_energy"]


def test_momentum_conserved_with_friction_and_damping():
    sim = _gas(64, friction=0.5, restitution=0.7)
    p0 = sim.sample()["momentum"]
    scale = np.sum(sim.state.mass * np.linalg.norm(sim.state.v, axis=1))
    for _ in range(1500):
        sim.step()
    assert sim.nlist.builds > 3
    assert np.all(np.abs(sim.sample()["momentum"] - p0) < 1e-12 * scale)


def test_energy_drift_bounded_and_second_order():
    drifts = []
    for fraction in (32, 64, 128):
        sim = _gas(fraction)
        e0 = _energy(sim)
        t_end = 600 * sim.dt * fraction / 32
        worst = 0.0
        while sim.time < t_end:
            sim.step()
            worst = max(worst, abs(_energy(sim) - e0) / e0)
        drifts.append(worst)
    assert drifts[0] < 1e-2
    # halving dt divides the error by about four
    assert 3.0 < drifts[0] / drifts[1] < 5.5
    assert 3.0 < drifts[1] / drifts[2] < 5.5
