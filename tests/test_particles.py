"""Start states: packings up to phi = 0.64 within the overlap tolerance, reproducible;
files in CSV, HDF5 and LAMMPS data (atom style sphere)."""
import h5py
import numpy as np
import pytest

from pdem.box import Box
from pdem.neighbours import brute_force_pairs
from pdem.simulation import initial_state
from conftest import scene_from, simulation


def _packing(phi, seed=1, **sizes):
    sizes = sizes or {"diameter": 1.0}
    return scene_from({"particles": {"volume_fraction": phi, "density": 1.0, "seed": seed, **sizes},
                       "box": {"boundary": "periodic", "size_in_diameters": [8, 8, 8]},
                       "contact": {"stiffness": 1e4}})


def _worst_overlap(state, box):
    pairs = brute_force_pairs(state.x, state.radius, 0.0, box.lengths, box.periodic, 0.0)
    worst = 0.0
    for i, j in pairs:
        d = state.x[i] - state.x[j]
        d -= np.rint(d / box.lengths) * box.lengths
        overlap = state.radius[i] + state.radius[j] - np.linalg.norm(d)
        worst = max(worst, overlap / (2 * min(state.radius[i], state.radius[j])))
    return worst, len(pairs)


@pytest.mark.parametrize("phi,sizes", [
    (0.64, {}),
    (0.58, {"size_distribution": "uniform", "min_diameter": 0.8, "max_diameter": 1.2}),
    (0.5, {"size_distribution": "discrete", "diameters": [0.7, 1.3], "number_fractions": [2, 1]}),
])
def test_random_packing_reaches_phi_within_tolerance(phi, sizes):
    scene = _packing(phi, **sizes)
    box = Box(scene.derived.box, "periodic")
    state = initial_state(scene, box)
    achieved = np.sum(4 / 3 * np.pi * state.radius ** 3) / box.volume
    assert abs(achieved - phi) < 0.01
    worst, touching = _worst_overlap(state, box)
    assert worst <= scene.particles.overlap_tolerance
    assert np.all((state.x >= 0) & (state.x < box.lengths))
    if "diameters" in sizes:
        small = np.isclose(state.radius, 0.35).mean()
        assert abs(small - 2 / 3) < 0.05


def test_packing_is_reproducible_from_the_seed():
    a = initial_state(_packing(0.5, seed=7), Box([8.0] * 3, "periodic"))
    b = initial_state(_packing(0.5, seed=7), Box([8.0] * 3, "periodic"))
    c = initial_state(_packing(0.5, seed=8), Box([8.0] * 3, "periodic"))
    assert np.array_equal(a.x, b.x) and not np.array_equal(a.x, c.x)


def _write_inputs(tmp_path, x, v, r, ids):
    csv = tmp_path / "state.csv"
    rows = ["id,x,y,z,vx,vy,vz,radius"] + [",".join([str(ids[k])] + [repr(float(q)) for q in (*x[k], *v[k], r[k])])
                                            for k in range(len(r))]
    csv.write_text("\n".join(rows) + "\n")
    h5 = tmp_path / "state.h5"
    with h5py.File(h5, "w") as f:
        for k, name in enumerate("xyz"):
            f[name] = x[:, k]
            f["v" + name] = v[:, k]
        f["radius"] = r
        f["id"] = ids
    data = tmp_path / "state.data"
    lines = ["LAMMPS data file via write_data", "", f"{len(r)} atoms", "1 atom types", "",
             "-1.0 7.0 xlo xhi", "-1.0 7.0 ylo yhi", "-1.0 7.0 zlo zhi", "", "Atoms # sphere", ""]
    lines += [f"{ids[k]} 1 {float(2 * r[k])!r} 1.909859317 {float(x[k, 0] - 1)!r} {float(x[k, 1] - 1)!r} {float(x[k, 2] - 1)!r} 0 0 0"
              for k in range(len(r))]
    lines += ["", "Velocities", ""] + [f"{ids[k]} {float(v[k, 0])!r} {float(v[k, 1])!r} {float(v[k, 2])!r} 0 0 0" for k in range(len(r))]
    data.write_text("\n".join(lines) + "\n")
    return csv, h5, data


def test_state_files_csv_hdf5_lammps_agree(tmp_path):
    rng = np.random.default_rng(3)
    n = 20
    ids = rng.permutation(np.arange(100, 100 + n))
    x = np.column_stack([np.arange(n) % 4 * 2.0 + 0.5, np.arange(n) // 4 % 4 * 2.0 + 0.5, np.arange(n) // 16 * 2.0 + 0.5])
    v = rng.normal(size=(n, 3))
    r = rng.uniform(0.3, 0.5, n)
    states = []
    for path in _write_inputs(tmp_path, x, v, r, ids):
        tables = {"particles": {"arrangement": "file", "file": str(path), "density": 1.909859317},
                  "box": {"boundary": "periodic", "size": [8.0, 8.0, 8.0]},
                  "contact": {"stiffness": 1e4}}
        if path.suffix == ".data":
            del tables["box"]["size"]       # the data file has the box
            del tables["particles"]["density"]
        sim = simulation(tables)
        o = np.argsort(sim.state.ids)
        states.append((sim.state.ids[o], sim.state.x[o], sim.state.v[o], sim.state.radius[o], sim.state.mass[o]))
        assert sim.scene.derived.box == pytest.approx([8.0] * 3)
    o = np.argsort(ids)
    for got in states:
        assert np.array_equal(got[0], ids[o])
        assert np.allclose(got[1], x[o], rtol=0, atol=1e-12)
        assert np.allclose(got[2], v[o], rtol=0, atol=1e-12)
        assert np.allclose(got[3], r[o], rtol=0, atol=1e-15)
        assert np.allclose(got[4], 1.909859317 * 4 / 3 * np.pi * r[o] ** 3)


def test_bad_state_file_is_refused(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y,z\n1,2,3\n")
    from pdem.errors import SceneError
    with pytest.raises(SceneError, match="particles.file.*missing columns"):
        scene_from({"particles": {"arrangement": "file", "file": str(bad), "density": 1.0},
                    "box": {"boundary": "periodic", "size": [8.0, 8.0, 8.0]}, "contact": {"stiffness": 1.0}})


def test_start_temperatures_follow_their_ids_from_csv_and_from_a_results_file(tmp_path):
    """A T column gives each particle (by id, in any row order) its start temperature
    in every shell; a pdem results file restarts from its last snapshot's T_vol."""
    import h5py
    ids = np.array([7, 3, 5])
    x = np.array([[1.0, 1.0, 1.0], [3.0, 1.0, 1.0], [5.0, 1.0, 1.0]])
    T = np.array([700.0, 300.0, 500.0])
    csv_file = tmp_path / "hot.csv"
    csv_file.write_text("id,x,y,z,vx,vy,vz,radius,T\n" + "".join(
        f"{i},{p[0]},{p[1]},{p[2]},0,0,0,0.5,{t}\n" for i, p, t in zip(ids, x, T)))
    results = tmp_path / "previous.h5"
    with h5py.File(results, "w") as f:
        last = f.create_group("snapshots/40")
        for name, value in (("x", x), ("v", np.zeros((3, 3))), ("omega", np.zeros((3, 3))),
                            ("radius", np.full(3, 0.5)), ("id", ids), ("T_vol", T)):
            last[name] = value
    for path in (csv_file, results):
        tables = {"particles": {"arrangement": "file", "file": str(path), "density": 1.0},
                  "box": {"boundary": "periodic", "size": [8.0, 8.0, 8.0]}, "contact": {"stiffness": 1e4},
                  "thermal": {"model": "radial", "shells": 4, "conductivity": 1.0, "heat_capacity": 1.0,
                              "heat_transfer_coefficient": 0.0, "fluid_temperature": 300.0}}
        sim = simulation(tables)
        n = sim.state.n_owned
        by_id = dict(zip(sim.state.ids[:n].tolist(), sim.thermal.T[:n].tolist()))
        for i, t in zip(ids, T):
            assert by_id[int(i)] == [t] * 4
