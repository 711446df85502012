"""Start-state files are checked when the scene loads: a file that cannot start a run
(coincident or deeply overlapping pairs, particles outside the walls or far outside
the box, ids outside [0, 2**31 - 1], non-finite values) is refused through the CLI with
exit 2, one line naming particles.file and the particle ids, and nothing written."""
import os
import warnings

import h5py
import numpy as np
import pytest

from pdem.cli import main
from pdem.ids import ID_LIMIT

D = 1e-3                   # particle diameter [m]
R = D / 2
L = 8 * D                  # box edge [m]
COLUMNS = "id,x,y,z,vx,vy,vz,radius"


def scene_text(file, boundary="periodic", extra=""):
    shear = "" if boundary == "periodic" else "[shear]\nrate = 1.0\n"
    return f"""
[particles]
arrangement = "file"
file = "{file}"
density = 2500.0
{extra}
[box]
boundary = "{boundary}"
size = [{L!r}, {L!r}, {L!r}]
{shear}
[contact]
stiffness = 1000.0
[integration]
steps = 2
[output]
series_interval = 1
"""


def write_csv(folder, rows, header=COLUMNS, name="state.csv"):
    path = folder / name
    path.write_text(header + "\n" + "".join(",".join(str(v) for v in row) + "\n" for row in rows))
    return path


def lattice_rows(n=8, first_id=0):
    """Well separated particles at rest: a valid start state to spoil one row of."""
    rows = []
    for k in range(n):
        x, y, z = (k % 2) * 3 * D + 2 * D, (k // 2 % 2) * 3 * D + 2 * D, (k // 4) * 3 * D + 2 * D
        rows.append([first_id + k, x, y, z, 0.0, 0.0, 0.0, R])
    return rows


def cli(argv):
    """pdem.cli.main in this process: (exit status, stdout, stderr, warnings)."""
    import contextlib
    import io
    out, err = io.StringIO(), io.StringIO()
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        warnings.simplefilter("always")
        code = main(argv)
    return code, out.getvalue(), err.getvalue(), [str(w.message) for w in caught]


def refused(tmp_path, scene, *words, sets=()):
    """`pdem run` refuses the scene: exit 2, one line naming particles.file (or the key in
    words) and every word, no warnings, and no results (nor .partial) written."""
    out = tmp_path / "out" / "results.h5"
    out.parent.mkdir(exist_ok=True)
    extra = [a for s in sets for a in ("--set", s)]
    code, stdout, stderr, caught = cli(["run", str(scene), "--out", str(out), *extra])
    lines = stderr.strip().splitlines()
    assert code == 2, (stdout, stderr)
    assert len(lines) == 1 and lines[0].startswith("pdem: scene error: "), stderr
    assert "Traceback" not in stderr and not caught, caught
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert os.listdir(out.parent) == []
    return lines[0]


def accepted(scene, *sets):
    code, stdout, stderr, caught = cli(["validate", str(scene)] + [a for s in sets for a in ("--set", s)])
    assert code == 0 and "ok" in stdout, stderr
    assert stderr == "" and not caught


def scene_with(tmp_path, rows, boundary="periodic", header=COLUMNS, extra=""):
    path = write_csv(tmp_path, rows, header)
    scene = tmp_path / "scene.toml"
    scene.write_text(scene_text(path.name, boundary, extra))
    return scene


def test_a_valid_file_loads_and_runs(tmp_path):
    scene = scene_with(tmp_path, lattice_rows())
    accepted(scene)
    out = tmp_path / "r.h5"
    code, _, stderr, _ = cli(["run", str(scene), "--out", str(out)])
    assert code == 0, stderr
    assert out.exists()


def test_coincident_particles_are_refused_by_id(tmp_path):
    rows = lattice_rows()
    rows.append([41, *rows[3][1:4], 0.0, 0.0, 0.0, R])       # on top of id 3
    line = refused(tmp_path, scene_with(tmp_path, rows), "particles.file", "3 and 41", "coincident",
                   "particles.overlap_tolerance")
    assert "1 pair(s)" in line


@pytest.mark.parametrize("boundary", ["periodic", "lees_edwards", "walls"])
def test_overlap_beyond_the_tolerance_is_refused_within_it_accepted(tmp_path, boundary):
    rows = lattice_rows()
    rows[5][1] = rows[4][1] + 0.9 * D                        # ids 4 and 5 overlap by 0.1 d
    scene = scene_with(tmp_path, rows, boundary)
    refused(tmp_path, scene, "particles.file", "4 and 5 (0.1)", "particles.overlap_tolerance = 0.05")
    accepted(scene, "particles.overlap_tolerance=0.2")
    rows[5][1] = rows[4][1] + 0.97 * D                       # 0.03 d: within the file default
    accepted(scene_with(tmp_path, rows, boundary))


def test_overlap_across_a_periodic_face_is_found(tmp_path):
    rows = lattice_rows()
    rows[0][1], rows[1][1] = 0.2 * D, L - 0.6 * D            # 0.2 d apart through x = 0
    rows[1][2:4] = rows[0][2:4]
    refused(tmp_path, scene_with(tmp_path, rows), "0 and 1 (0.2)")


def test_walls_bound_y_but_not_x(tmp_path):
    """Between walls y is not periodic: a pair across y = 0 / y = H does not touch, and
    centres outside [0, H] or deep in a wall are refused."""
    rows = lattice_rows()
    rows[0][2], rows[2][2] = 0.51 * D, L - 0.51 * D           # near each wall, far apart
    rows[2][1], rows[2][3] = rows[0][1], rows[0][3]
    accepted(scene_with(tmp_path, rows, "walls"))
    for y, why in ((-0.1 * D, "below"), (L + 0.2 * D, "above"), (0.4 * D, "0.1 d in the bottom wall"),
                   (L - 0.44 * D, "0.06 d in the top wall")):
        rows = lattice_rows()
        rows[6][2] = y
        line = refused(tmp_path, scene_with(tmp_path, rows, "walls"), "particles.file", "ids 6", "walls")
        assert "H = 0.008 m" in line, why
    rows = lattice_rows()
    rows[6][2] = 0.48 * D                                      # 0.02 d into the wall: within 0.05
    accepted(scene_with(tmp_path, rows, "walls"))


def test_positions_far_outside_a_periodic_box_are_refused_slightly_outside_accepted(tmp_path):
    rows = lattice_rows()
    rows[2][1] = -0.1 * D                                      # a results file: wrapped at rebuilds only
    accepted(scene_with(tmp_path, rows))
    rows[2][3] = 3.5 * L
    refused(tmp_path, scene_with(tmp_path, rows), "particles.file", "ids 2", "outside the periodic box")


@pytest.mark.parametrize("bad_id,shown", [(-1, "-1"), (ID_LIMIT, str(ID_LIMIT)), (1.5, "1.5"), ("nan", "nan"),
                                          (1e30, "1e+30")])
def test_ids_outside_the_supported_range_are_refused(tmp_path, bad_id, shown):
    rows = lattice_rows()
    rows[3][0] = bad_id
    refused(tmp_path, scene_with(tmp_path, rows), "particles.file", shown, f"[0, {ID_LIMIT - 1}]")


def test_the_largest_id_is_accepted_and_repeated_ids_refused(tmp_path):
    rows = lattice_rows()
    rows[3][0] = ID_LIMIT - 1
    accepted(scene_with(tmp_path, rows))
    rows[4][0] = ID_LIMIT - 1
    refused(tmp_path, scene_with(tmp_path, rows), "particles.file", "unique", str(ID_LIMIT - 1))


@pytest.mark.parametrize("column,value,what", [
    (1, "nan", "position"), (3, "inf", "position"), (4, "-inf", "velocity"), (6, "nan", "velocity"),
    (7, "inf", "radius"), (7, "nan", "radius"), (7, "-0.0005", "radius"), (7, "0", "radius"),
])
def test_non_finite_values_are_refused_by_id(tmp_path, column, value, what):
    rows = lattice_rows(first_id=10)
    rows[5][column] = value
    refused(tmp_path, scene_with(tmp_path, rows), "particles.file", what, "ids 15")


def test_non_finite_spin_and_temperature_are_refused(tmp_path):
    rows = [row + [0.0, 0.0, 0.0] for row in lattice_rows()]
    rows[2][9] = "nan"
    refused(tmp_path, scene_with(tmp_path, rows, header=COLUMNS + ",wx,wy,wz"), "spin", "ids 2")


def test_rows_of_the_wrong_length_are_refused(tmp_path):
    rows = lattice_rows()
    rows[1] = rows[1][:-1]
    refused(tmp_path, scene_with(tmp_path, rows), "particles.file", "data line 2 has 7 values")


def test_a_generated_count_beyond_the_id_range_is_refused(tmp_path):
    scene = tmp_path / "big.toml"
    scene.write_text(f"""
[particles]
count = {ID_LIMIT}
diameter = 1e-9
density = 1.0
[box]
boundary = "periodic"
size = [1.0, 1.0, 1.0]
[contact]
stiffness = 1.0
""")
    refused(tmp_path, scene, "particles.count", "2147483647")
    text = scene.read_text().replace(f"count = {ID_LIMIT}", "volume_fraction = 0.5")
    scene.write_text(text)
    refused(tmp_path, scene, "particles.volume_fraction", "2147483647")


def _results_file(path, x, ids):
    n = len(ids)
    with h5py.File(path, "w") as f:
        last = f.create_group("snapshots/40")
        for name, value in (("x", x), ("v", np.zeros((n, 3))), ("omega", np.zeros((n, 3))),
                            ("radius", np.full(n, R)), ("id", np.asarray(ids))):
            last[name] = value


def test_a_results_file_as_start_state_is_checked_too(tmp_path):
    rows = lattice_rows()
    x = np.array([row[1:4] for row in rows], dtype=float)
    ids = [row[0] for row in rows]
    _results_file(tmp_path / "previous.h5", x, ids)
    scene = tmp_path / "restart.toml"
    scene.write_text(scene_text("previous.h5"))
    accepted(scene)
    x[7] = x[2]
    _results_file(tmp_path / "previous.h5", x, ids)
    refused(tmp_path, scene, "particles.file", "2 and 7", "coincident")
    _results_file(tmp_path / "previous.h5", x[:7], [0, 1, 2, 3, 4, 5, -7])
    refused(tmp_path, scene, "particles.file", "-7")


def _lammps_data(path, x, ids, diameter=D):
    lines = ["LAMMPS data file via write_data", "", f"{len(ids)} atoms", "1 atom types", "",
             f"0.0 {L!r} xlo xhi", f"0.0 {L!r} ylo yhi", f"0.0 {L!r} zlo zhi", "", "Atoms # sphere", ""]
    lines += [f"{i} 1 {diameter!r} 2500.0 {float(p[0])!r} {float(p[1])!r} {float(p[2])!r} 0 0 0" for i, p in zip(ids, x)]
    path.write_text("\n".join(lines) + "\n")


def test_a_dense_lammps_data_file_loads_and_a_bad_one_is_refused(tmp_path):
    """A dense saved state (a cubic lattice compressed to 3 % overlaps, as a sheared
    bed holds) loads at the file default; ids >= 2**31 and overlaps are refused."""
    n_side = 8
    spacing = L / n_side
    grid = (np.stack(np.meshgrid(*[np.arange(n_side)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) * spacing
    ids = np.arange(1, len(grid) + 1)
    diameter = spacing / 0.97
    _lammps_data(tmp_path / "dense.data", grid, ids, diameter)
    scene = tmp_path / "dense.toml"
    scene.write_text(scene_text("dense.data").replace(f"size = [{L!r}, {L!r}, {L!r}]", "")
                     .replace("density = 2500.0", ""))
    accepted(scene)
    refused(tmp_path, scene, "particles.file", "particles.overlap_tolerance = 0.01",
            sets=["particles.overlap_tolerance=0.01"])
    _lammps_data(tmp_path / "dense.data", grid, ids + ID_LIMIT, diameter)
    refused(tmp_path, scene, "particles.file", str(ID_LIMIT + 1), "id range")


def test_a_tolerance_above_the_health_guard_is_refused(tmp_path):
    """A state the health guard would stop at its first step is refused at load."""
    scene = scene_with(tmp_path, lattice_rows())
    refused(tmp_path, scene, "particles.overlap_tolerance", "integration.max_overlap",
            sets=["particles.overlap_tolerance=0.3", "integration.max_overlap=0.2"])
    accepted(scene, "particles.overlap_tolerance=0.3", "integration.max_overlap=0.4")


def test_an_hdf5_file_is_checked_chunk_by_chunk(tmp_path, monkeypatch):
    """An HDF5 file is read in chunks (here 3 rows): a bad value in the last chunk is
    named by its id, an id repeated in two chunks is refused by the run and by
    validate, and the count covers every chunk."""
    import pdem.particles as particles
    monkeypatch.setattr(particles, "CHUNK_ROWS", 3)
    rows = lattice_rows()
    def write(rows):
        table = np.array(rows, dtype=float)
        with h5py.File(tmp_path / "state.h5", "w") as f:
            for k, name in enumerate(COLUMNS.split(",")):
                f[name] = table[:, k].astype(np.int64) if name == "id" else table[:, k]
        scene = tmp_path / "scene.toml"
        scene.write_text(scene_text("state.h5"))
        return scene
    scene = write(rows)
    code, stdout, stderr, _ = cli(["validate", str(scene)])
    assert code == 0 and "8 particles" in stdout, stderr
    bad = [row[:] for row in rows]
    bad[7][7] = float("nan")                             # radius of id 7, in the third chunk
    refused(tmp_path, write(bad), "particles.file", "radius", "ids 7")
    repeated = [row[:] for row in rows]
    repeated[6][0] = 1                                   # id 1 in the first and the third chunk
    line = refused(tmp_path, write(repeated), "particles.file", "repeated: 1")
    code, _, stderr, _ = cli(["validate", str(write(repeated))])
    assert code == 2 and stderr.strip() == line
