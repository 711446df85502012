"""The contacts' near list: between its remakes the force pass walks only the listed
pairs that were within a tenth of the skin of touching, which must change nothing
(the same contacts in the same order: the same sums to the bit) and must never miss
a pair that touches."""
import numpy as np
import pytest

from pdem.box import image_shifts
from pdem.contacts import NEAR_OFF, NEAR_USE
from conftest import simulation

SHEARED = {"particles": {"volume_fraction": 0.58, "diameter": 1.0, "density": 1.0, "seed": 11},
           "box": {"boundary": "lees_edwards", "size_in_diameters": [7, 7, 7]},
           "shear": {"rate": 1.0, "gdot_star": 0.02},
           "contact": {"friction": 0.5, "restitution": 0.8}}
FAST = {**SHEARED, "shear": {"rate": 1.0, "gdot_star": 0.1}}         # the fastest shear the scenes allow
WALLS = {"particles": {"volume_fraction": 0.55, "diameter": 1.0, "density": 1.0, "seed": 3},
         "box": {"boundary": "walls", "size_in_diameters": [7, 8, 7]},
         "shear": {"rate": 1.0, "gdot_star": 0.05},
         "contact": {"friction": 0.3, "restitution": 0.7}}
HEATED = {**SHEARED, "thermal": {"model": "lumped", "conductivity": 1.0, "heat_capacity": 1.0,
                                 "heat_transfer_coefficient": 0.5, "fluid_temperature": 300.0,
                                 "initial_temperature": 300.0, "top_temperature": 400.0,
                                 "bottom_temperature": 300.0, "fixed_region_thickness": 1.0,
                                 "coupling_interval": 1}}


def _touching_pairs(sim):
    """The listed pairs whose spheres overlap now, from the positions alone."""
    st, nl = sim.state, sim.nlist
    n = st.n_owned
    rows = np.repeat(np.arange(n), np.diff(nl.start[:n + 1]))
    cols = nl.partners[:len(rows)]
    shifts = np.empty((27, 3))
    image_shifts(sim.box.lengths, sim.pair_offset, shifts)
    d = st.x[rows] - st.x[cols] - shifts[nl.images[:len(rows)].astype(np.int64)]
    return np.nonzero(np.sum(d * d, axis=1) < (st.radius[rows] + st.radius[cols]) ** 2)[0]


@pytest.mark.parametrize("tables, walks", [(SHEARED, 250), (FAST, 20), (WALLS, 80)],
                         ids=["sheared", "fastest_shear", "walls"])
def test_no_touching_pair_is_ever_outside_the_near_list(tables, walks):
    """Checked on every step that walks the near list; the fastest shear remakes it
    after a step or two and mostly walks the whole list (NEAR_SHORTEST)."""
    sim = simulation(tables)
    walked = 0
    for _ in range(400):
        sim.step()
        if sim.contacts.last_near_mode != NEAR_USE:
            continue
        walked += 1
        near = sim.contacts.near[0][0, :sim.contacts.near_segments[0][0, 1]]
        touching = _touching_pairs(sim)
        assert len(touching) > 50
        assert np.isin(touching, near).all()
    assert sim.contacts.near_builds > 10 and walked > walks


@pytest.mark.parametrize("tables", [SHEARED, WALLS, HEATED], ids=["sheared", "walls", "heated"])
def test_the_near_list_changes_nothing(tables):
    near, whole = simulation(tables), simulation(tables)
    whole.near_mode_of_step = lambda rebuilt, measure: NEAR_OFF
    for block in range(6):
        near.run(100)
        whole.run(100)
        near.step(with_stress=True)          # a sampled step: the stress and the heat flux too
        whole.step(with_stress=True)
    assert near.contacts.near_builds > 10 and whole.contacts.near_builds == 0
    for a, b in zip(near.wrapped_owned(), whole.wrapped_owned()):
        assert np.array_equal(a, b)
    assert np.array_equal(near.contacts.stress, whole.contacts.stress)
    assert np.array_equal(near.contacts.hist, whole.contacts.hist)
    if near.thermal is not None:
        assert np.array_equal(near.thermal.T_shells, whole.thermal.T_shells)
        assert np.array_equal(near.thermal.flux_cond, whole.thermal.flux_cond)
