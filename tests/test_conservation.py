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


def test_unobserved_steps_leave_their_closing_half_kick_to_the_next():
    """run() lets a step nothing samples leave its closing half-kick to the next step's
    opening one (one pass for both); the trajectory is that of separate half-kicks to
    round-off (two half-kicks against one full one, over 60 frictional steps with
    rebuilds), velocities are synchronised whenever run() returns, and momentum is
    kept to round-off along the way."""
    stepped, ran = _gas(64, friction=0.5, restitution=0.7), _gas(64, friction=0.5, restitution=0.7)
    ran.scene.output.series_interval = 1000          # nothing observes steps 1 .. 59
    scale = np.sum(stepped.state.mass * np.linalg.norm(stepped.state.v, axis=1))
    p0 = stepped.sample()["momentum"]
    for _ in range(60):
        stepped.step()
    ran.run(59)
    assert not ran.kick_pending                      # synchronised on return (59: the last step is sampled)
    ran.run(1)
    assert stepped.nlist.builds > 1 and ran.nlist.builds == stepped.nlist.builds
    order_s, order_r = np.argsort(stepped.state.ids), np.argsort(ran.state.ids)
    v_scale = np.abs(stepped.state.v).max()
    np.testing.assert_allclose(ran.state.v[order_r], stepped.state.v[order_s], rtol=0, atol=1e-9 * v_scale)
    np.testing.assert_allclose(ran.state.x[order_r], stepped.state.x[order_s], rtol=0, atol=1e-9)
    assert np.any(ran.state.v[order_r] != stepped.state.v[order_s])     # they did take different roads
    assert np.all(np.abs(ran.sample()["momentum"] - p0) < 1e-12 * scale)


def test_a_deferred_half_kick_never_outlives_run_not_even_on_an_exception():
    """A pending half-kick never outlives run(): not when run() stops on an exception
    either (the velocities a caller then reads are synchronised)."""
    sim = _gas(64)
    sim.scene.output.series_interval = 1000
    calls = []

    def progress(done):
        calls.append(sim.kick_pending)
        if done == 5:
            raise KeyboardInterrupt
    try:
        sim.run(50, progress=progress)
    except KeyboardInterrupt:
        pass
    assert calls == [True] * 5 and not sim.kick_pending
