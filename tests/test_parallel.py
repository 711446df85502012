"""The same scene on 1 and K ranks (mpiexec, oversubscribed where K > cores): the
answer must not depend on K. Tolerances: per-id positions and velocities 1e-9 of the
field's largest magnitude and every series 1e-10 of its own; round-off from the
different summation order grows over 200 steps of a dense flow to ~1e-12 here."""
import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import ROOT, SCENES

BIN = os.path.dirname(sys.executable)
MPIEXEC = shutil.which("mpiexec", path=BIN + os.pathsep + os.environ.get("PATH", ""))
pytestmark = pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec: pip install mpich")
WORKER = os.path.join(ROOT, "tests", "mpi_worker.py")

# about 2,000 particles that move enough in 200 steps to cross slab faces
SMALL = ["--set", "box.size_in_diameters=[12, 12, 12]", "--set", "shear.gdot_star=0.05",
         "--set", "particles.velocity_fluctuation=0.01", "--set", "output.series_interval=20",
         "--set", "output.snapshot_interval=100"]


def pdem_run(ranks, scene, out, *args):
    command = [MPIEXEC, "-n", str(ranks)] if ranks > 1 else []
    result = subprocess.run(command + [sys.executable, "-m", "pdem.cli", "run", scene, "--out", str(out), *args],
                            capture_output=True, text=True, timeout=600)
    return result


def assert_same_run(one, many, skip=()):
    with h5py.File(one) as a, h5py.File(many) as b:
        assert a.attrs["n_ranks"] == 1 and b.attrs["n_ranks"] > 1
        assert sorted(a["series"]) == sorted(b["series"])
        assert sorted(a["snapshots"], key=int) == sorted(b["snapshots"], key=int)
        for key in a["series"]:
            if key.startswith("decomposition_") or key == "neighbour_builds" or key.endswith("_residual") or key in skip:
                continue
            x, y = a["series"][key][()], b["series"][key][()]
            assert x.shape == y.shape
            assert np.array_equal(np.isnan(x), np.isnan(y)), key      # NaN: not yet defined (on both)
            x, y = x[~np.isnan(x)], y[~np.isnan(y)]
            scale = np.abs(x).max() if x.size else 0.0
            assert np.all(np.abs(x - y) <= 1e-10 * scale), key
        for step in a["snapshots"]:
            sa, sb = a["snapshots"][step], b["snapshots"][step]
            assert np.array_equal(sa["id"][()], sb["id"][()])
            assert sorted(sa) == sorted(sb)
            for field in ("x", "v", "omega", "radius"):
                x, y = sa[field][()], sb[field][()]
                assert np.all(np.abs(x - y) <= 1e-9 * np.abs(x).max()), (step, field)
            for field in ("T", "T_surface", "T_vol"):      # the thermal models: temperatures per id
                if field in sa:
                    x, y = sa[field][()], sb[field][()]
                    assert np.all(np.abs(x - y) <= 1e-10 * np.abs(x).max()), (step, field)
        assert b["series/decomposition_migrations"][-1] > 0, "no particle changed rank: nothing was tested"


@pytest.mark.parametrize("name", ["sheared_box", "wall_shear"])
def test_one_and_two_ranks_agree(tmp_path, name):
    scene = os.path.join(SCENES, name + ".toml")
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    for ranks, out in ((1, one), (2, two)):
        result = pdem_run(ranks, scene, out, "--steps", "200", *SMALL)
        assert result.returncode == 0, result.stderr
    with h5py.File(one) as f:
        assert 1800 < len(f["snapshots/0/id"]) < 2200
        T = f["snapshots/200/T"][()]
        assert T.shape[1] == 10 and T.max() - T.min() > 1.0     # heat is moving
    assert_same_run(one, two)


@pytest.mark.parametrize("ranks", [3, 4])
def test_three_and_four_ranks_agree_with_one(tmp_path, ranks):
    scene = os.path.join(SCENES, "sheared_box.toml")
    one, many = tmp_path / "one.h5", tmp_path / "many.h5"
    for k, out in ((1, one), (ranks, many)):
        result = pdem_run(k, scene, out, "--steps", "200", *SMALL)
        assert result.returncode == 0, result.stderr
    assert_same_run(one, many)


NO_SHARED_MEMORY = """
import sys
from mpi4py import MPI
import decomposition.slab as slab


class Refused:                      # MPI_Win_allocate_shared as on a node without shared memory
    @staticmethod
    def Allocate_shared(*args, **kwargs):
        raise MPI.Exception(MPI.ERR_NO_MEM)


class WithoutSharedWindows:
    def __getattr__(self, name):
        return Refused if name == "Win" else getattr(MPI, name)


slab.MPI = WithoutSharedWindows()
from pdem.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_a_node_without_shared_memory_gets_one_line_and_messages_still_run(tmp_path):
    """decomposition.ghost_transport = "auto" shares a window between the ranks of a node;
    where that cannot be allocated each rank says so in one line naming the key and the
    fix, the job ends non-zero and no results file appears; with the fix ("messages")
    the same node runs the scene."""
    script = tmp_path / "no_shared_memory.py"
    script.write_text(NO_SHARED_MEMORY)
    scene = os.path.join(SCENES, "sheared_box.toml")

    def run(out, *extra):
        return subprocess.run([MPIEXEC, "-n", "2", sys.executable, str(script), "run", scene, "--out", str(out),
                               "--steps", "5", *extra], capture_output=True, text=True, timeout=300)
    refused = run(tmp_path / "refused.h5")
    assert refused.returncode != 0
    lines = [line for line in refused.stderr.splitlines() if line.startswith("pdem:")]
    assert lines and all("decomposition.ghost_transport" in line and '"messages"' in line for line in lines), \
        refused.stderr[-2000:]
    assert "Traceback" not in refused.stderr
    assert not (tmp_path / "refused.h5").exists()
    fixed = run(tmp_path / "fixed.h5", "--set", 'decomposition.ghost_transport="messages"')
    assert fixed.returncode == 0, fixed.stderr[-2000:]
    with h5py.File(tmp_path / "fixed.h5") as f:
        assert list(f["series/step"][()])[-1] == 5


def test_too_many_ranks_is_refused_with_the_largest_allowed(tmp_path):
    out = tmp_path / "x.h5"
    result = pdem_run(4, os.path.join(SCENES, "sheared_box.toml"), out, "--steps", "10",
                      "--set", "box.size_in_diameters=[12, 12, 3]")
    assert result.returncode != 0
    lines = [line for line in result.stderr.splitlines() if line.startswith("pdem:")]
    assert len(lines) == 1 and "at most 2 ranks" in lines[0] and "decomposition.axis" in lines[0]
    assert "Traceback" not in result.stderr
    assert os.listdir(tmp_path) == []


def test_sliding_contact_keeps_its_spring_across_a_slab_face(tmp_path):
    """Two spheres pressed together and sliding along x while both cross z = Lz/2
    (the face between rank 0 and rank 1) during the contact."""
    d = 1e-3
    csv = tmp_path / "pair.csv"
    z0 = 4 * d - 0.15 * d
    csv.write_text("id,x,y,z,vx,vy,vz,radius\n"
                   f"7,{4 * d!r},{4 * d - 0.4999 * d!r},{z0!r},0.25,0.03,6.0,{d / 2!r}\n"
                   f"9,{4 * d!r},{4 * d + 0.4999 * d!r},{z0!r},-0.25,-0.03,6.0,{d / 2!r}\n")
    scene = tmp_path / "pair.toml"
    scene.write_text("""
[particles]
arrangement = "file"
file = "pair.csv"
density = 2500.0
[box]
boundary = "periodic"
size = [0.008, 0.008, 0.008]
[contact]
stiffness = 1000.0
restitution = 0.7
friction = 0.3
[integration]
steps = 60
[output]
series_interval = 1
snapshot_interval = 30
""")
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    for ranks, out in ((1, one), (2, two)):
        result = pdem_run(ranks, str(scene), out)
        assert result.returncode == 0, result.stderr
    with h5py.File(two) as f:
        touching = f["series/n_contacts"][()]
        migrations = f["series/decomposition_migrations"][()]
        crossed = int(np.argmax(migrations > 0))
        assert migrations[-1] == 2 and touching[crossed] == 1 and touching[crossed + 5] == 1
        spin = f["snapshots/60/omega"][()]
        assert np.abs(spin).max() > 1.0        # the spring turned them
    assert_same_run(one, two)


@pytest.mark.parametrize("case", ["ids_conserved", "ghost_partners", "balance", "balance_time",
                                  "one_rank_without_ghosts", "start_file_per_slab", "ghost_update_forms",
                                  "checkpoint_read_per_rank"])
@pytest.mark.parametrize("boundary", ["lees_edwards", "walls"])
def test_inside_an_mpi_job(case, boundary):
    result = subprocess.run([MPIEXEC, "-n", "2", sys.executable, WORKER, case, boundary],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("ok"), result.stdout
    # a request never completed (a non-blocking ghost send nobody waited for) shows here
    assert "pending" not in result.stderr, result.stderr[-3000:]


def test_gathered_snapshot_rows_reach_the_root_in_id_order_part_by_part():
    """The root of a gathered snapshot holds one part of its rows, not all of them
    (mpi_worker.py snapshot_rows_in_id_order; the key range does not depend on the
    boundary, so it runs once)."""
    result = subprocess.run([MPIEXEC, "-n", "2", sys.executable, WORKER, "snapshot_rows_in_id_order", "lees_edwards"],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("ok"), result.stdout


@pytest.mark.parametrize("boundary", ["lees_edwards", "walls"])
def test_ranks_on_different_nodes_use_the_window_and_messages_together(boundary):
    """What a run across the nodes of a cluster does at each face between two nodes,
    on one machine: four ranks taken as two nodes of two (mpi_worker.py)."""
    result = subprocess.run([MPIEXEC, "-n", "4", sys.executable, WORKER, "ranks_on_two_nodes", boundary],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("ok"), result.stdout
    assert "pending" not in result.stderr, result.stderr[-3000:]


def test_per_rank_snapshot_files_join_into_the_gathered_layout(tmp_path):
    scene = os.path.join(SCENES, "sheared_box.toml")
    gathered, joined = tmp_path / "g.h5", tmp_path / "sub" / "j.h5"
    joined.parent.mkdir()
    for out, mode in ((gathered, "gathered"), (joined, "per_rank")):
        result = pdem_run(2, scene, out, "--steps", "40", *SMALL, "--set", f"decomposition.snapshots={mode!r}")
        assert result.returncode == 0, result.stderr
    assert sorted(os.listdir(joined.parent)) == ["j.h5", "j.rank0000.h5", "j.rank0001.h5", "j.xdmf"]
    moved = tmp_path / "moved"
    shutil.move(str(joined.parent), str(moved))       # sources are relative: the folder can move
    with h5py.File(gathered) as a, h5py.File(moved / "j.h5") as b:
        for step in a["snapshots"]:
            assert b["snapshots"][step]["x"].is_virtual
            order = np.argsort(b["snapshots"][step]["id"][()])
            for field in ("id", "x", "v", "omega", "radius"):
                assert np.array_equal(a["snapshots"][step][field][()], b["snapshots"][step][field][()][order])
            assert a["snapshots"][step].attrs["time"] == b["snapshots"][step].attrs["time"]


@pytest.mark.parametrize("shadowing", ["points", "beams"])
def test_radiation_on_one_and_two_ranks_agree(tmp_path, shadowing):
    """The view factors of pairs split by a slab face use F_ji from the other rank, and
    between view-factor updates the pair factors migrate with their particles;
    temperatures per id must not depend on the split (the beams: nor on the order in
    which a row meets its neighbours)."""
    scene = os.path.join(SCENES, "radiation_shear.toml")
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    extra = ["--set", "thermal.coupling_interval=10", "--set", "radiation.emissivity=0.7",
             "--set", "radiation.view_factor_interval=20", "--set", f"radiation.shadowing='{shadowing}'"]
    for ranks, out in ((1, one), (2, two)):
        result = pdem_run(ranks, scene, out, "--steps", "400", *SMALL, *extra)
        assert result.returncode == 0, result.stderr
    with h5py.File(two) as f:
        assert np.abs(f["series/q_rad"][-1]).max() > 0
        assert f["series/decomposition_ghosts"][-1] > 0
        assert f["series/neighbour_builds"][-1] > 10 and f["series/decomposition_migrations"][-1] > 0
    # temperatures, heat rates and energies agree; the q_rad diagnostic: see the next test
    assert_same_run(one, two, skip=("q_rad", "q_tot"))
    with h5py.File(one) as a, h5py.File(two) as b:
        x, y = a["series/q_rad"][()], b["series/q_rad"][()]
        assert np.all(np.abs(x - y) <= 1e-3 * np.abs(x).max())


@pytest.mark.parametrize("shadowing", ["points", "beams"])
def test_radiating_walls_on_one_and_two_ranks_agree(tmp_path, shadowing):
    """Wall-bounded shear with hot walls radiating: the wall factors migrate with their
    particles; temperatures, energies and series agree per id."""
    scene = os.path.join(SCENES, "wall_shear.toml")
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    extra = ["--set", "radiation.model='view_factor'", "--set", "thermal.top_temperature=1000.0",
             "--set", f"radiation.shadowing='{shadowing}'",
             "--set", "thermal.coupling_interval=10", "--set", "radiation.view_factor_interval=5",
             "--set", "particles.velocity_fluctuation=0.02",
             "--set", "output.series_interval=20", "--set", "output.snapshot_interval=100"]
    for ranks, out in ((1, one), (2, two)):
        result = pdem_run(ranks, scene, out, "--steps", "400", *extra)
        assert result.returncode == 0, result.stderr
    with h5py.File(two) as f:
        assert f["series/decomposition_migrations"][-1] > 0
    assert_same_run(one, two)


def test_radiative_flux_series_agrees_to_round_off(tmp_path):
    scene = os.path.join(SCENES, "radiation_shear.toml")
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    for ranks, out in ((1, one), (2, two)):
        assert pdem_run(ranks, scene, out, "--steps", "60", *SMALL, "--set", "thermal.coupling_interval=10").returncode == 0
    with h5py.File(one) as a, h5py.File(two) as b:
        x, y = a["series/q_rad"][()], b["series/q_rad"][()]
        assert np.all(np.abs(x - y) <= 1e-10 * np.abs(x).max())


def test_a_start_state_built_per_slab_is_the_one_rank_state(tmp_path):
    """A box of 34 d in z is packed in two blocks; on two ranks each builds only the
    blocks of its slab (pdem.packing.blocked_packing): the start snapshot is the one
    rank's bit for bit, and the run agrees as any other."""
    scene = os.path.join(SCENES, "sheared_box.toml")
    one, two = tmp_path / "one.h5", tmp_path / "two.h5"
    sizes = [*SMALL, "--set", "box.size_in_diameters=[6, 6, 34]"]
    for ranks, out in ((1, one), (2, two)):
        result = pdem_run(ranks, scene, out, "--steps", "100", *sizes)
        assert result.returncode == 0, result.stderr
    with h5py.File(one) as a, h5py.File(two) as b:
        for field in ("id", "x", "v", "radius"):
            assert np.array_equal(a["snapshots/0"][field][()], b["snapshots/0"][field][()]), field
    assert_same_run(one, two)


@pytest.mark.parametrize("boundary", ["lees_edwards", "walls"])
def test_packing_blocks_shared_among_three_ranks_give_the_one_process_state(boundary):
    """Each block of a random packing packed once, on the rank whose slab holds its
    centre (mpi_worker.py blocks_shared_among_ranks)."""
    result = subprocess.run([MPIEXEC, "-n", "3", sys.executable, WORKER, "blocks_shared_among_ranks", boundary],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("ok"), result.stdout


FILE_SCENE = """
[particles]
arrangement = "file"
file = "{file}"
density = 2500.0
[box]
boundary = "lees_edwards"
size = {box}
[shear]
rate = 10.0
gdot_star = 0.05
[contact]
restitution = 0.9
friction = 0.1
[integration]
steps = 200
[output]
series_interval = 20
snapshot_interval = 100
[thermal]
model = "radial"
shells = 4
peclet = 1.0
biot = 1.0
conductivity = 1.0
top_temperature = 400.0
bottom_temperature = 300.0
fixed_region_thickness = 1.5e-3
"""


def test_a_start_file_read_per_slab_runs_as_on_one_rank(tmp_path):
    """A start state (2,000 particles, rows shuffled, a T column) as CSV, HDF5 columns and
    LAMMPS data: on two ranks an HDF5 file is read by both in chunks keeping their slab,
    a text file parsed by the root and scattered (pdem.particles.StartFile); each starts
    from exactly the file's state and runs as the one-rank run of the CSV file does."""
    from conftest import write_state_file
    from pdem.box import Box
    from pdem.scene import load_scene
    from pdem.simulation import initial_state
    packed = load_scene(os.path.join(SCENES, "sheared_box.toml"), [s for s in SMALL if s != "--set"])
    d = packed.derived
    state = initial_state(packed, Box(d.box, "lees_edwards", d.shear_rate))
    rng = np.random.default_rng(5)
    temperature = 300.0 + 100.0 * state.x[:, 1] / d.box[1] + rng.uniform(0, 5, len(state.radius))
    order = rng.permutation(len(state.radius))
    runs = {}
    for fmt, ranks in (("csv", 1), ("csv", 2), ("h5", 2), ("data", 2)):
        start = write_state_file(tmp_path / f"start.{fmt}", state, d.box, temperature, order)
        scene = tmp_path / f"{fmt}.toml"
        scene.write_text(FILE_SCENE.format(file=os.path.basename(start), box=list(d.box)))
        out = tmp_path / f"{fmt}_{ranks}.h5"
        result = pdem_run(ranks, str(scene), out)
        assert result.returncode == 0, result.stderr
        runs[fmt, ranks] = out
    with h5py.File(runs["csv", 1]) as f:
        first = {k: f["snapshots/0"][k][()] for k in ("id", "x", "v", "omega", "radius", "T_vol")}
    by_id = np.argsort(state.ids)
    assert np.array_equal(first["x"], state.x[by_id]) and np.array_equal(first["v"], state.v[by_id])
    assert np.allclose(first["T_vol"], temperature[by_id], rtol=1e-12)     # each particle's own T
    for fmt in ("csv", "h5", "data"):
        with h5py.File(runs[fmt, 2]) as f:
            snap = f["snapshots/0"]
            ids = snap["id"][()] - (1 if fmt == "data" else 0)      # LAMMPS ids count from 1
            assert np.array_equal(ids, first["id"]), fmt
            for field in ("x", "v", "omega", "radius") + (("T_vol",) if fmt != "data" else ()):
                assert np.array_equal(snap[field][()], first[field]), (fmt, field)
    assert_same_run(runs["csv", 1], runs["csv", 2])
    assert_same_run(runs["csv", 1], runs["h5", 2])


def test_overlaps_and_repeated_ids_across_slab_faces_are_refused_on_two_ranks(tmp_path):
    """The pair check runs on each rank's slab with its ghosts: a pair across the face
    between the two slabs is found and counted once, ids repeated in different slabs
    are found; every rank stops with the same one line and nothing is written."""
    from conftest import write_state_file
    from pdem.particles import ParticleState
    d = 1e-3
    L = 8 * d
    grid = (np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), -1).reshape(-1, 3) * 3 + 1.5) * d
    cases = {"pair": ([[3.5 * d, 3.5 * d, 3.6 * d], [3.5 * d, 3.5 * d, 4.5 * d]], [41, 42],
                      ["1 pair(s)", "41 and 42 (0.1)"]),
             "ids": ([[3.5 * d, 3.5 * d, 3.0 * d], [3.5 * d, 3.5 * d, 6.5 * d]], [41, 41],
                     ["ids must be unique", "repeated: 41"])}
    for name, (extra, extra_ids, words) in cases.items():
        for fmt in ("csv", "h5"):
            x = np.vstack([grid, extra])
            n = len(x)
            state = ParticleState(x, np.zeros((n, 3)), np.full(n, 0.5 * d), 2500.0,
                                  ids=np.r_[np.arange(8), extra_ids])
            start = write_state_file(tmp_path / f"{name}.{fmt}", state, [L] * 3)
            scene = tmp_path / "scene.toml"
            scene.write_text(f"""
[particles]
arrangement = "file"
file = "{os.path.basename(start)}"
density = 2500.0
[box]
boundary = "periodic"
size = [{L!r}, {L!r}, {L!r}]
[contact]
stiffness = 1000.0
[integration]
steps = 2
""")
            out = tmp_path / "out" / "r.h5"
            out.parent.mkdir(exist_ok=True)
            result = pdem_run(2, str(scene), out)
            lines = [line for line in result.stderr.splitlines() if line.strip()]
            assert result.returncode == 2 and len(lines) == 1, result.stderr
            assert lines[0].startswith("pdem: scene error: particles.file") and "Traceback" not in result.stderr
            for word in words:
                assert word in lines[0], (name, fmt, word, lines[0])
            assert os.listdir(out.parent) == []
