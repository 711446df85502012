"""Cell-list half lists equal the brute-force pair sets in every box kind."""
import numpy as np
import pytest

from pdem.neighbours import Frame, NeighbourList, brute_force_pairs
from conftest import scene_from
from pdem.simulation import initial_state
from pdem.box import Box


def _pairs(nlist, order):
    """(i, j) pairs of the list, in the indices before the sort."""
    out = set()
    for i in range(len(nlist.start) - 1):
        for k in range(nlist.start[i], nlist.start[i + 1]):
            a, b = order[i], order[nlist.partners[k]]
            out.add((min(a, b), max(a, b)))
    return out


@pytest.mark.parametrize("boundary,offset_fraction,dist,edges", [
    ("periodic", 0.0, "monodisperse", [9, 7, 5]),
    ("lees_edwards", 0.37, "monodisperse", [9, 7, 5]),
    ("lees_edwards", 0.93, "uniform", [9, 7, 5]),
    ("walls", 0.0, "uniform", [9, 7, 5]),
    # >= 4 cells on every axis: the direct path (one image per run of cells), runs broken at the x wrap
    ("lees_edwards", 0.61, "uniform", [13, 10, 9]),
    ("periodic", 0.0, "monodisperse", [12, 9, 8]),
])
def test_cell_list_equals_brute_force(boundary, offset_fraction, dist, edges):
    sizes = {"diameter": 1.0} if dist == "monodisperse" else {"min_diameter": 0.6, "max_diameter": 1.4,
                                                               "size_distribution": "uniform"}
    scene = scene_from({"particles": {"volume_fraction": 0.45, "density": 1.0, "seed": 9, **sizes},
                        "box": {"boundary": boundary, "size_in_diameters": edges},
                        "contact": {"stiffness": 1e4}, "integration": {"neighbour_skin": 0.3}})
    d = scene.derived
    box = Box(d.box, boundary)
    state = initial_state(scene, box)
    offset = offset_fraction * d.box[0]
    offset -= d.box[0] * np.floor(offset / d.box[0] + 0.5)       # as Box.offset reduces it
    nlist = NeighbourList(Frame.whole_box(box), 2 * state.radius.max(), d.skin)
    order = nlist.sort_order(state.x, len(state.x))
    nlist.build(state.x[order], state.radius[order], len(state.x), box.lengths, offset)
    listed = _pairs(nlist, order)
    brute = set(brute_force_pairs(state.x, state.radius, d.skin, box.lengths, box.periodic, offset))
    assert len(brute) > len(state.x)          # the test has pairs to find
    assert listed == brute
    # each pair once
    assert nlist.n_pairs == len(listed)


def test_stored_images_give_the_minimum_image_after_motion():
    """Positions are wrapped only at rebuilds; the image stored per pair, displaced with
    the sheared offset, must equal the minimum image while the list is valid."""
    from conftest import simulation
    from pdem.box import image_shifts, minimum_image
    sim = simulation({"particles": {"volume_fraction": 0.5, "diameter": 1.0, "density": 1.0, "seed": 4},
                      "box": {"boundary": "lees_edwards", "size_in_diameters": [8, 8, 8]},
                      "shear": {"rate": 1.0}, "contact": {"stiffness": 1e4},
                      "integration": {"neighbour_skin": 0.5}})
    builds = sim.nlist.builds
    crossed = False
    for _ in range(400):
        sim.step()
        crossed |= bool(np.any(sim.state.x < 0) or np.any(sim.state.x >= sim.box.lengths))
        if sim.nlist.builds > builds:
            break
        last_valid = (sim.state.x.copy(), sim.pair_offset, sim.box.offset)
    x, pair_offset, offset = last_valid
    table = np.empty((27, 3))
    image_shifts(sim.box.lengths, pair_offset, table)
    nl = sim.nlist
    for i in range(len(x)):
        for k in range(nl.start[i], nl.start[i + 1]):
            j = nl.partners[k]
            via_image = x[i] - x[j] - table[nl.images[k]]
            dx, dy, dz, *_ = minimum_image(*(x[i] - x[j]), sim.box.lengths, sim.box.periodic, offset)
            if np.linalg.norm(via_image) < 0.5 * sim.box.lengths[0] * 0.9:
                assert np.allclose(via_image, (dx, dy, dz), atol=1e-9)
    assert crossed   # some particle left the box between rebuilds


@pytest.mark.parametrize("boundary", ["lees_edwards", "walls"])
def test_no_contact_is_missed_between_rebuilds(boundary):
    """The rebuild check measures displacements relative to the shear flow; at every
    step each touching pair (brute force) must be in the list."""
    from conftest import simulation
    sim = simulation({"particles": {"volume_fraction": 0.55, "diameter": 1.0, "density": 1.0, "seed": 6},
                      "box": {"boundary": boundary, "size_in_diameters": [7, 7, 7]},
                      "shear": {"rate": 1.0, "gdot_star": 0.05},
                      "contact": {"friction": 0.5}})
    checked = 0
    for step in range(600):
        sim.step()
        if step % 3:
            continue
        _, x, _, _, radius = sim.wrapped_owned()
        ids = sim.state.ids
        touching = {(min(ids[i], ids[j]), max(ids[i], ids[j]))
                    for i, j in brute_force_pairs(x, radius, 0.0, sim.box.lengths, sim.box.periodic, sim.box.offset)}
        nl = sim.nlist
        listed = {(min(ids[i], ids[nl.partners[k]]), max(ids[i], ids[nl.partners[k]]))
                  for i in range(len(ids)) for k in range(nl.start[i], nl.start[i + 1])}
        assert touching <= listed
        checked += len(touching)
    assert checked > 1000
    assert 2 <= sim.nlist.builds < 150     # the lists were reused, and rebuilt


@pytest.mark.parametrize("offset", [0.0, 3.0974])
def test_a_list_built_between_rebuilds_holds_the_pairs_of_centres_outside_the_frame(offset):
    """Between rebuilds the centres are not wrapped: one counted in the edge cell of
    the grid can sit outside it, along x by the flow's drift in a sheared box. The
    radiation list of a 12 d box (reach 3 d = the cell width) missed the pair of a
    centre 0.054 d past x = 0 and one 2.99 d away through the face (two cells off;
    found by a 1-rank / 2-rank run that disagreed). Searched in a wrapped copy: against
    brute force, with 300 centres moved up to 0.6 d past the x faces and up to 0.05 d past
    the y and z faces (across the sheared y faces too), and every pair's image code giving its
    displacement as the positions stand."""
    from pdem.box import image_shifts
    rng = np.random.default_rng(4)
    box = np.array([12.0, 12.0, 12.0])
    x = rng.uniform(0.0, 1.0, (2000, 3)) * box
    x[0], x[1] = (-0.054, 0.731, 0.800), (8.974, 0.392, 0.729)        # the pair that was missed
    moved = rng.choice(np.arange(2, 2000), 300, replace=False)
    x[moved, 0] = np.where(x[moved, 0] < 6.0, -1.0, 1.0) * rng.uniform(0.0, 0.6, 300) + np.where(
        x[moved, 0] < 6.0, 0.0, 12.0)
    x[moved, 1:] = np.where(x[moved, 1:] < 6.0, -1.0, 1.0) * rng.uniform(0.0, 0.05, (300, 2)) + np.where(
        x[moved, 1:] < 6.0, 0.0, 12.0)
    radius = np.full(len(x), 0.5)
    periodic = np.array([1, 1, 1])
    expected = {tuple(sorted(p)) for p in brute_force_pairs(x, radius, 2.0, box, periodic, offset)}
    assert (0, 1) in expected
    order = np.arange(len(x))
    shift = np.empty((27, 3))
    image_shifts(box, offset, shift)

    def listed(unwrapped):
        nlist = NeighbourList(Frame(np.zeros(3), box, periodic), 1.0, 2.0)
        nlist.build(x, radius, len(x), box, offset, unwrapped=unwrapped)
        rows = np.repeat(np.arange(len(x)), np.diff(nlist.start))
        gap = x[rows] - x[nlist.partners[:nlist.n_pairs]] - shift[nlist.images[:nlist.n_pairs]]
        assert np.all(np.linalg.norm(gap, axis=1) < 3.0)                  # the codes as x stands
        return _pairs(nlist, order)

    assert np.any(x < 0.0, axis=0).all() and np.any(x >= box, axis=0).all()     # outside on every face
    assert listed(True) == expected
    assert (0, 1) not in listed(False)           # the defect: searched as it is


@pytest.mark.parametrize("count", [20, 3000])
def test_the_cell_order_is_the_stable_sort_by_cell(count):
    """sort_order: the rows by cell, ties in their given order (the order every list and
    its force sums follow), whether it counts per cell (dense) or sorts (a dilute bed,
    cells many more than particles); centres outside the frame go to its edge cells."""
    from pdem.neighbours import cell_index
    rng = np.random.default_rng(count)
    frame = Frame(np.zeros(3), np.array([12.0, 10.0, 9.0]), np.array([1, 0, 1]))
    nlist = NeighbourList(frame, 1.0, 0.1)
    x = rng.uniform(-1.0, 13.0, (count, 3))
    order = nlist.sort_order(x, count - 5)
    cells = cell_index(x, count - 5, frame.origin, frame.extent, nlist.ncell)
    assert np.array_equal(order, np.argsort(cells, kind="stable"))
    assert (np.prod(nlist.ncell) > 4 * (count - 5)) == (count == 20)      # both ways taken


def test_a_first_build_of_a_long_reaching_list_is_sized_by_the_bed(monkeypatch):
    """The radiation list (3 d centre distance, ~60 pairs per row) overflowed the first
    build's room of 8 per row and was built twice; sized by the bed's density it is
    built once, with room within 25 % of what it holds (15 % measured), and holds
    the brute-force pairs."""
    from pdem import neighbours
    scene = scene_from({"particles": {"volume_fraction": 0.55, "diameter": 1.0, "density": 1.0, "seed": 5},
                        "box": {"boundary": "periodic", "size_in_diameters": [10, 10, 10]},
                        "contact": {"stiffness": 1e4}})
    box = Box(scene.derived.box, "periodic")
    state = initial_state(scene, box)
    calls = []
    kernel = neighbours.build_half_list
    monkeypatch.setattr(neighbours, "build_half_list", lambda *a: calls.append(1) or kernel(*a))
    nlist = NeighbourList(Frame.whole_box(box), 1.0, 2.0)
    order = nlist.sort_order(state.x, len(state.x))
    nlist.build(state.x[order], state.radius[order], len(state.x), box.lengths, 0.0)
    n = len(state.x)
    assert nlist.n_pairs > 40 * n                 # far beyond the 8 per row of the default room
    assert len(calls) == 1
    assert nlist.n_pairs <= len(nlist.partners) <= 1.25 * nlist.n_pairs + 16      # 1.15 measured
    assert _pairs(nlist, order) == set(brute_force_pairs(state.x, state.radius, 2.0, box.lengths, box.periodic, 0.0))


@pytest.mark.parametrize("boundary,offset_fraction", [("periodic", 0.0), ("lees_edwards", 0.37)])
def test_a_long_reaching_list_with_runs_over_a_word_holds_the_brute_force_pairs(boundary, offset_fraction):
    """The build tests a run's candidates 64 at a time, a bit each: with a 3 d reach in a
    box of 5 cells per axis (one image per run: the direct path) a run of three cells
    (four across a sheared face) holds ~85 candidates, more than a word, and the list
    still holds every brute-force pair once (the radiation's list of a sheared box)."""
    scene = scene_from({"particles": {"volume_fraction": 0.55, "diameter": 1.0, "density": 1.0, "seed": 7},
                        "box": {"boundary": boundary, "size_in_diameters": [16, 16, 16]},
                        "contact": {"stiffness": 1e4}})
    box = Box(scene.derived.box, boundary)
    state = initial_state(scene, box)
    offset = offset_fraction * box.lengths[0]
    offset -= box.lengths[0] * np.floor(offset / box.lengths[0] + 0.5)       # as Box.offset reduces it
    nlist = NeighbourList(Frame.whole_box(box), 1.0, 2.0)
    order = nlist.sort_order(state.x, len(state.x))
    nlist.build(state.x[order], state.radius[order], len(state.x), box.lengths, offset)
    from pdem.neighbours import cell_index
    assert np.all(nlist.ncell >= 4)            # the direct path
    cells = cell_index(state.x[order], len(state.x), nlist.frame.origin, nlist.frame.extent, nlist.ncell)
    assert 3 * np.median(np.bincount(cells)) > 64           # runs longer than a word
    listed = _pairs(nlist, order)
    assert listed == set(brute_force_pairs(state.x, state.radius, 2.0, box.lengths, box.periodic, offset))
    assert nlist.n_pairs == len(listed)
