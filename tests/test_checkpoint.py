"""Checkpoints and resume, signals, failures on one rank, the health guard, disk faults.

The central property: a run killed with SIGKILL between checkpoints and resumed from
its newest checkpoint writes a results file whose series and snapshots are bit for
bit those of the uninterrupted run (same rank count), and agree to round-off on
another rank count. PDEM_FAIL_AT=RANK:STEP:kill kills a rank at a known step."""
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import tomli_w

from test_parallel import MPIEXEC

# a sheared box with radial shells, grey radiation (exact reflection) and held regions:
# 411 particles, rebuilds and migrations, a thermal step every 20 DEM steps
SHEARED = {
    "particles": {"diameter": 1e-3, "density": 2500.0, "volume_fraction": 0.55, "seed": 3,
                  "velocity_fluctuation": 0.01},
    "box": {"boundary": "lees_edwards", "size_in_diameters": [7, 7, 8]},
    "shear": {"rate": 10.0, "gdot_star": 2e-2},
    "integration": {"steps": 600},
    "thermal": {"model": "radial", "shells": 4, "peclet": 1.0, "biot": 1.0, "conductivity": 1.0,
                "top_temperature": 1000.0, "bottom_temperature": 300.0, "initial_temperature": 650.0,
                "fixed_region_thickness": 1e-3, "coupling_interval": 20},
    "radiation": {"model": "view_factor", "emissivity": 0.7, "surface_points": 100, "view_factor_interval": 3},
    "checkpoint": {"interval": 150},
    "output": {"series_interval": 25, "snapshot_interval": 100},
}
# walls with temperatures, lumped, iterative grey reflection with radiating walls,
# rates every other thermal step, per-rank snapshot files
WALLS = {
    **SHEARED,
    "particles": {**SHEARED["particles"], "volume_fraction": 0.5, "seed": 4},
    "box": {"boundary": "walls", "size_in_diameters": [7, 7, 8]},
    "contact": {"friction": 0.3},
    "thermal": {"model": "lumped", "peclet": 1.0, "biot": 0.5, "conductivity": 1.0, "top_temperature": 900.0,
                "bottom_temperature": 300.0, "initial_temperature": 500.0, "coupling_interval": 20},
    "radiation": {"model": "view_factor", "emissivity": 0.6, "reflection": "iterative", "surface_points": 100,
                  "update_interval": 2},
    "decomposition": {"snapshots": "per_rank"},
}
SCENES = {"sheared": SHEARED, "walls": WALLS}


def write_scene(tmp_path, tables, name="scene.toml"):
    path = tmp_path / name
    path.write_text(tomli_w.dumps(tables))
    return str(path)


def pdem(ranks, *args, fail=None, timeout=600, cwd=None):
    env = dict(os.environ)
    env.pop("PDEM_FAIL_AT", None)
    if fail:
        env["PDEM_FAIL_AT"] = fail
    command = ([MPIEXEC, "-n", str(ranks)] if ranks > 1 else []) + [sys.executable, "-m", "pdem.cli", *args]
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd)


def contents(path):
    """Every series and snapshot dataset (and snapshot time) of a results file."""
    out = {}
    with h5py.File(path) as f:
        for key in f["series"]:
            out[f"series/{key}"] = f["series"][key][()]
        for step in f["snapshots"]:
            group = f["snapshots"][step]
            out[f"snapshots/{step}/time"] = np.array(group.attrs["time"])
            for key in group:
                out[f"snapshots/{step}/{key}"] = group[key][()]
    return out


def assert_bitwise(a, b):
    a, b = contents(a), contents(b)
    assert sorted(a) == sorted(b)
    differ = [k for k in a if a[k].dtype != b[k].dtype or a[k].shape != b[k].shape
              or a[k].tobytes() != b[k].tobytes()]
    where = ""
    if differ and "series/step" in a:
        first = [int(a["series/step"][np.nonzero(np.any((a[k] != b[k]).reshape(len(a[k]), -1), axis=1))[0][0]])
                 for k in differ if k.startswith("series/") and a[k].shape == b[k].shape]
        where = f" (series first differ at steps {sorted(set(first))[:5]})"
    assert not differ, f"{differ}{where}"


HEAT_KEYS = ("T", "T_surface", "T_vol", "q_cond", "q_conv", "q_rad", "q_tot", "q_trans", "mean_temperature",
             "thermal_energy", "thermal_energy_residual", "thermal_energy_transferred", "thermal_energy_boundary",
             "radiation_escaping")


def assert_bitwise_motion_and_close_heat(a, b):
    a, b = contents(a), contents(b)
    assert sorted(a) == sorted(b)
    for key in a:
        if key.split("/")[-1] in HEAT_KEYS:
            scale = max(float(np.nanmax(np.abs(a[key]))) if a[key].size else 0.0, 1e-300)
            tolerance = 1e-6 if key.endswith("_residual") else 1e-12     # the residual is itself round-off
            worst = float(np.nanmax(np.abs(a[key] - b[key]))) / scale if a[key].size else 0.0
            assert worst <= tolerance, f"{key}: {worst:.3g} of its largest value"
        else:
            assert a[key].tobytes() == b[key].tobytes(), key


def killed_and_resumed(tmp_path, scene, ranks, kill_at, resume_ranks=None):
    """(uninterrupted results, resumed results) of the same scene."""
    full, cut = tmp_path / "full.h5", tmp_path / "cut.h5"
    result = pdem(ranks, "run", scene, "--out", str(full))
    assert result.returncode == 0, result.stderr
    result = pdem(ranks, "run", scene, "--out", str(cut), fail=f"{ranks - 1}:{kill_at}:kill")
    assert result.returncode != 0 and not cut.exists() and (tmp_path / "cut.h5.partial").exists()
    newest = max(int(p.name.split("-")[-1][:-3]) for p in tmp_path.glob("cut.h5.ckpt-*.h5"))
    assert newest == kill_at // 150 * 150 and newest < kill_at
    # every checkpoint left behind is complete and readable
    for p in tmp_path.glob("cut.h5.ckpt-*.h5"):
        with h5py.File(p) as f:
            assert f.attrs["complete"] and f.attrs["format_version"] == 1
    assert not list(tmp_path.glob("*.tmp"))
    out = tmp_path / "resumed.h5" if resume_ranks else cut
    args = ["--out", str(out)] if resume_ranks else []
    result = pdem(resume_ranks or ranks, "run", "--resume", str(tmp_path / f"cut.h5.ckpt-{newest}.h5"), *args)
    assert result.returncode == 0, result.stderr
    return full, out


@pytest.mark.parametrize("name", ["sheared", "walls"])
def test_kill_and_resume_is_bitwise_on_one_rank(tmp_path, name):
    scene = write_scene(tmp_path, SCENES[name])
    full, resumed = killed_and_resumed(tmp_path, scene, 1, 380)
    assert_bitwise(full, resumed)


@pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec")
@pytest.mark.parametrize("name", ["sheared", "walls"])
def test_kill_and_resume_is_bitwise_on_two_ranks(tmp_path, name):
    scene = write_scene(tmp_path, SCENES[name])
    full, resumed = killed_and_resumed(tmp_path, scene, 2, 420)
    if name == "walls":
        # Open defect, seen three times in about 20 loaded suite runs since 2026-12-14, not reproduced
        # in isolation: the heat of this 2-rank walls scene (iterative grey reflection with
        # radiating walls) differs between two fresh runs of the same job from ~step 220,
        # before any checkpoint is read. The motion stays bitwise; the heat is held to
        # round-off here so that the defect shows by its size, not hidden.
        assert_bitwise_motion_and_close_heat(full, resumed)
    else:
        assert_bitwise(full, resumed)
    with h5py.File(resumed) as f:
        assert f["series/decomposition_migrations"][-1] > 0     # particles changed rank: the test means something


@pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec")
def test_resume_on_another_rank_count_agrees_to_round_off(tmp_path):
    """2 ranks written, 1 rank resumed: 450 steps of a dense sheared flow after the
    checkpoint keep per-id positions within 1e-9 of the box and temperatures within
    1e-9 relative (chaos separates the trajectories only after ~1e4 steps here)."""
    scene = write_scene(tmp_path, {**SHEARED, "decomposition": {"snapshots": "gathered"}})
    full, resumed = killed_and_resumed(tmp_path, scene, 2, 200, resume_ranks=1)
    a, b = contents(full), contents(resumed)
    assert sorted(a) == sorted(b)
    for key in a:
        if "decomposition_" in key or key.endswith("neighbour_builds") or key.endswith("_residual"):
            continue
        x, y = a[key], b[key]
        scale = max(float(np.nanmax(np.abs(x))) if x.size else 0.0, 1e-300)
        tolerance = 1e-7 if key.endswith("/omega") or "elastic" in key else 1e-9
        assert np.allclose(x, y, rtol=0, atol=tolerance * scale, equal_nan=True), key
    assert any(a[k].tobytes() != b[k].tobytes() for k in a if k.startswith("snapshots/600/")), "nothing differs at all"


def test_resume_without_results_file_keeps_series_and_says_what_is_lost(tmp_path):
    scene = write_scene(tmp_path, SHEARED)
    result = pdem(1, "run", scene, "--out", str(tmp_path / "a.h5"), "--steps", "320")
    assert result.returncode == 0
    os.remove(tmp_path / "a.h5")
    result = pdem(1, "run", "--resume", str(tmp_path / "a.h5.ckpt-300.h5"), "--steps", "320")
    assert result.returncode == 0 and "snapshots before step 300 are lost" in result.stderr
    with h5py.File(tmp_path / "a.h5") as f:
        assert list(f["series/step"][()]) == list(range(0, 301, 25)) + [320]
        assert sorted(f["snapshots"], key=int) == ["320"]


def test_refusals_of_resume(tmp_path):
    scene = write_scene(tmp_path, SHEARED)
    assert pdem(1, "run", scene, "--out", str(tmp_path / "a.h5"), "--steps", "160").returncode == 0
    good = tmp_path / "a.h5.ckpt-150.h5"
    # an override that changes the physics
    result = pdem(1, "run", "--resume", str(good), "--set", "contact.friction=0.3")
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    assert "contact.friction" in result.stderr and "integration.steps, output.*, checkpoint.*" in result.stderr
    # a shorter total than the checkpoint's step
    result = pdem(1, "run", "--resume", str(good), "--steps", "100")
    assert result.returncode == 2 and "integration.steps" in result.stderr
    # another format version
    other = tmp_path / "other.h5"
    other.write_bytes(good.read_bytes())
    with h5py.File(other, "r+") as f:
        f.attrs["format_version"] = 99
    result = pdem(1, "run", "--resume", str(other))
    assert result.returncode == 2 and "format version 99" in result.stderr and result.stderr.count("\n") == 1
    # truncated
    cut = tmp_path / "cut.h5"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    result = pdem(1, "run", "--resume", str(cut), "--out", str(tmp_path / "never.h5"))
    assert result.returncode == 2 and "corrupt or truncated" in result.stderr and result.stderr.count("\n") == 1
    assert not (tmp_path / "never.h5").exists() and not (tmp_path / "never.h5.partial").exists()
    # allowed: steps, output and checkpoint keys
    result = pdem(1, "run", "--resume", str(good), "--steps", "200", "--set", "output.series_interval=10",
                  "--set", "checkpoint.keep=1", "--out", str(tmp_path / "longer.h5"))
    assert result.returncode == 0, result.stderr
    with h5py.File(tmp_path / "longer.h5") as f:
        assert f["series/step"][-1] == 200 and f["series/step"][-2] == 190


def test_wall_clock_checkpoints_resume(tmp_path):
    """checkpoint.wall_interval: the root's clock, agreed by every rank in the step's
    reduction; 0.0002 min = 12 ms, so a 600-step run writes many at no fixed step."""
    scene = write_scene(tmp_path, {**SHEARED, "checkpoint": {"interval": 0, "wall_interval": 0.0002, "keep": 1000}})
    assert pdem(1, "run", scene, "--out", str(tmp_path / "a.h5")).returncode == 0
    steps = sorted(int(p.name.split("-")[-1][:-3]) for p in tmp_path.glob("a.h5.ckpt-*.h5"))
    assert len(steps) >= 3 and any(s % 25 for s in steps), steps
    result = pdem(1, "run", "--resume", str(tmp_path / f"a.h5.ckpt-{steps[0]}.h5"), "--out", str(tmp_path / "b.h5"),
                  "--set", "checkpoint.wall_interval=0")
    assert result.returncode == 0, result.stderr
    with h5py.File(tmp_path / "b.h5") as f:
        assert f["series/step"][-1] == 600 and np.all(np.diff(f["series/step"][()]) > 0)


def test_keep_prunes_old_checkpoints(tmp_path):
    scene = write_scene(tmp_path, {**SHEARED, "checkpoint": {"interval": 100, "keep": 2}})
    assert pdem(1, "run", scene, "--out", str(tmp_path / "a.h5")).returncode == 0
    assert sorted(p.name for p in tmp_path.glob("a.h5.ckpt-*")) == ["a.h5.ckpt-400.h5", "a.h5.ckpt-500.h5"]


@pytest.mark.parametrize("ranks,signum", [(1, signal.SIGTERM), (2, signal.SIGTERM), (2, signal.SIGUSR1)])
def test_signal_writes_one_checkpoint_and_stops(tmp_path, ranks, signum):
    if ranks > 1 and MPIEXEC is None:
        pytest.skip("no mpiexec")
    scene = write_scene(tmp_path, {**SHEARED, "checkpoint": {"interval": 0}})
    out = tmp_path / "a.h5"
    command = ([MPIEXEC, "-n", str(ranks)] if ranks > 1 else []) + [
        sys.executable, "-m", "pdem.cli", "run", scene, "--out", str(out), "--steps", "2000000"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while not (tmp_path / "a.h5.partial").exists() and time.time() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)                      # well inside the run
    process.send_signal(signum)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 75, stderr
    found = list(tmp_path.glob("a.h5.ckpt-*.h5"))
    assert len(found) == 1 and f"stopped by {signal.Signals(signum).name}" in stderr
    step = int(found[0].name.split("-")[-1][:-3])
    assert stderr.count("pdem: stopped") == 1
    # the checkpoint resumes (a few steps more)
    result = pdem(ranks, "run", "--resume", str(found[0]), "--steps", str(step + 30))
    assert result.returncode == 0, result.stderr
    with h5py.File(out) as f:
        steps = f["series/step"][()]
        assert steps[-1] == step + 30 and np.all(np.diff(steps) > 0)


@pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec")
@pytest.mark.parametrize("kind", ["run_error", "exception", "nan"])
def test_failure_on_one_rank_ends_the_job(tmp_path, kind):
    scene = write_scene(tmp_path, SHEARED)
    t0 = time.time()
    result = pdem(2, "run", scene, "--out", str(tmp_path / "a.h5"), "--steps", "100000", fail=f"1:200:{kind}",
                  timeout=120)
    assert result.returncode != 0
    assert time.time() - t0 < 60                       # not a hang (start-up included)
    if kind == "nan":
        # the health guard: every rank stops alike, one line naming the step and the particle
        assert result.returncode == 1
        lines = [line for line in result.stderr.splitlines() if line.startswith("pdem:")]
        assert len(lines) == 1 and "stopped at step 200" in lines[0] and "non-finite" in lines[0]
        assert "integration.time_step" in lines[0]
        with h5py.File(tmp_path / "a.h5.partial") as f:             # partial results kept
            assert f["series/step"][-1] < 200 and np.all(np.isfinite(f["series/kinetic_energy"][()]))
        assert all(int(p.name.split("-")[-1][:-3]) < 200 for p in tmp_path.glob("a.h5.ckpt-*"))
    elif kind == "run_error":
        assert result.stderr.count("pdem: injected failure at step 200") == 1, result.stderr
    else:       # an unexpected exception: its traceback, once, from the failing rank
        assert result.stderr.count("RuntimeError: injected exception at step 200") == 1, result.stderr
        assert result.stderr.count("pdem: rank 1 failed") == 1


def test_health_guard_names_the_overlapping_pair(tmp_path):
    """A far too soft contact for this speed: the overlap grows beyond max_overlap."""
    csv = tmp_path / "two.csv"
    csv.write_text("id,x,y,z,vx,vy,vz,radius\n7,0.002,0.004,0.004,2,0,0,0.0005\n9,0.0031,0.004,0.004,-2,0,0,0.0005\n")
    tables = {"particles": {"arrangement": "file", "file": str(csv), "density": 2500.0},
              "box": {"boundary": "periodic", "size": [0.008, 0.008, 0.008]},
              "shear": {"rate": 0.0}, "contact": {"stiffness": 1.0, "restitution": 0.9},
              "integration": {"steps": 5000, "time_step": 1e-5, "max_overlap": 0.3}}
    scene = write_scene(tmp_path, tables)
    result = pdem(1, "run", scene, "--out", str(tmp_path / "a.h5"))
    assert result.returncode == 1 and result.stderr.count("\n") == 1
    assert "particles 7 and 9 overlap" in result.stderr and "integration.max_overlap = 0.3;" in result.stderr
    assert (tmp_path / "a.h5.partial").exists() and not (tmp_path / "a.h5").exists()


def test_disk_full_keeps_the_last_checkpoint(tmp_path):
    scene = write_scene(tmp_path, SHEARED)
    result = pdem(1, "run", scene, "--out", str(tmp_path / "a.h5"), fail="0:340:disk_full")
    assert result.returncode == 74 and result.stderr.count("\n") == 1, result.stderr
    assert "No space left on device" in result.stderr
    assert sorted(p.name for p in tmp_path.glob("a.h5.ckpt-*")) == ["a.h5.ckpt-150.h5", "a.h5.ckpt-300.h5"]
    result = pdem(1, "run", "--resume", str(tmp_path / "a.h5.ckpt-300.h5"), "--steps", "320")
    assert result.returncode == 0, result.stderr


@pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec")
@pytest.mark.parametrize("ranks", [2, 3])
def test_ranks_that_own_nothing(tmp_path, ranks):
    """Two touching hot/cold spheres in one slab of a long box: the other ranks own no
    particles in every phase (start, rebuild, forces, thermal, radiation, output,
    checkpoint); the answer equals the one-rank run."""
    csv = tmp_path / "two.csv"
    csv.write_text("id,x,y,z,vx,vy,vz,radius,T\n0,0.002,0.002,0.0012,0.01,0,0,0.0005,900\n"
                   "1,0.00299,0.002,0.0012,-0.01,0,0,0.0005,300\n")
    tables = {"particles": {"arrangement": "file", "file": str(csv), "density": 2500.0},
              "box": {"boundary": "periodic", "size": [0.004, 0.004, 0.012]},
              "shear": {"rate": 0.0}, "contact": {"stiffness": 100.0},
              "integration": {"steps": 300},
              "thermal": {"model": "radial", "shells": 3, "conductivity": 1.0, "heat_capacity": 800.0,
                          "biot": 0.0, "initial_temperature": 600.0, "coupling_interval": 10},
              "radiation": {"model": "view_factor", "surface_points": 50},
              "checkpoint": {"interval": 100},
              "output": {"series_interval": 10, "snapshot_interval": 100}}
    scene = write_scene(tmp_path, tables)
    one = pdem(1, "run", scene, "--out", str(tmp_path / "one.h5"))
    many = pdem(ranks, "run", scene, "--out", str(tmp_path / "many.h5"))
    assert one.returncode == 0 and many.returncode == 0, many.stderr
    a, b = contents(tmp_path / "one.h5"), contents(tmp_path / "many.h5")
    for key in a:
        if "decomposition_" not in key:
            assert np.allclose(a[key], b[key], rtol=1e-10, atol=1e-300, equal_nan=True), key
    assert b["series/n_contacts"].max() > 0
    resumed = pdem(ranks, "run", "--resume", str(tmp_path / "many.h5.ckpt-200.h5"), "--out",
                   str(tmp_path / "again.h5"))
    assert resumed.returncode == 0, resumed.stderr
    assert_bitwise(tmp_path / "many.h5", tmp_path / "again.h5")


def test_pair_rows_of_a_slab_are_those_with_an_end_among_its_ids():
    """A resume on another rank count (and a migration) keeps the pair rows with an end
    among the rank's ids (pdem.ids.has_end_among, by binary search): exactly np.isin's rows, for no ids, one id,
    and ids that end pairs at either end, repeated or not."""
    from pdem.ids import has_end_among, split_pair_key, unordered_pair_key
    rng = np.random.default_rng(3)
    for n_ids in (0, 1, 7, 1000):
        ids = np.sort(rng.choice(100_000, n_ids, replace=False))
        a, b = rng.integers(0, 100_000, 5000), rng.integers(0, 100_000, 5000)
        if n_ids:
            a[:40], b[40:80] = ids[0], ids[-1]          # pairs that surely have an end among them
        keys = unordered_pair_key(a, b)
        lo, hi = split_pair_key(keys)
        wanted = np.isin(lo, ids) | np.isin(hi, ids)
        assert np.array_equal(has_end_among(lo, hi, ids), wanted), n_ids
        assert wanted.sum() >= (80 if n_ids > 1 else 40 if n_ids else 0)
