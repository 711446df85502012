"""Contact history belongs to the pair: it survives neighbour rebuilds and the
spatial re-sorting that comes with them."""
import numpy as np
import pytest

from pdem.errors import RunError
from conftest import simulation

TABLES = {"particles": {"volume_fraction": 0.58, "diameter": 1.0, "density": 1.0, "seed": 11},
          "box": {"boundary": "lees_edwards", "size_in_diameters": [7, 7, 7]},
          "shear": {"rate": 1.0, "gdot_star": 0.02},
          "contact": {"friction": 0.5, "restitution": 0.8}}


def _by_id(sim):
    o = np.argsort(sim.state.ids)
    ids, x, v, omega, _ = sim.wrapped_owned()
    return x[o], v[o], omega[o]


def test_forced_rebuilds_change_nothing():
    plain, forced = simulation(TABLES), simulation(TABLES)
    plain.run(300)
    forced.run(300)
    for _ in range(60):            # a rebuild (re-sort, history by id) before every step
        plain.step()
        forced.rebuild()
        forced.step()
    assert forced.contacts.lost == 0
    assert forced.nlist.builds > plain.nlist.builds + 50
    sliding_springs = np.abs(forced.contacts.hist).sum()
    assert sliding_springs > 0 and forced.contacts.n_contacts > 100
    for a, b in zip(_by_id(plain), _by_id(forced)):
        scale = np.abs(a).max()
        assert np.allclose(a, b, rtol=0, atol=1e-9 * scale)


def test_losing_the_history_would_show():
    """The comparison above can fail: wiping the springs at one rebuild changes the flow."""
    plain, wiped = simulation(TABLES), simulation(TABLES)
    plain.run(300)
    wiped.run(300)
    wiped.rebuild()
    wiped.contacts.hist[:] = 0.0
    for _ in range(60):
        plain.step()
        wiped.step()
    a, b = _by_id(plain)[1], _by_id(wiped)[1]
    assert np.abs(a - b).max() > 1e-6 * np.abs(a).max()


def test_instability_is_reported_not_hidden():
    sim = simulation(TABLES)
    sim.state.v[0] = [1e6, 0.0, 0.0]   # a particle crossing the skin in one step
    with pytest.raises(RunError, match="lower integration.time_step"):
        sim.step()
