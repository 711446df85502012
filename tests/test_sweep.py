"""Sweeps: axes expand as documented; invalid points are refused before anything runs; a
three-point sweep with --jobs 2 tabulates every listed column with errors; a second run
skips finished points; a sweep stopped by SIGTERM resumes its points from their
checkpoints; points packed on sub-communicators of one mpiexec job give the same
results as local runs (the motion bit for bit); --slurm writes a valid array job; the plots are PNGs."""
import csv
import json
import math
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import tomli_w

import pdem
from pdem.sweep import load_sweep
from test_parallel import MPIEXEC

# 190 spheres, lumped heat with held regions, grey radiation: every table column is defined
BASE = {
    "particles": {"diameter": 1e-3, "density": 2500.0, "volume_fraction": 0.5, "seed": 2},
    "box": {"boundary": "lees_edwards", "size_in_diameters": [6, 6, 7]},
    "shear": {"rate": 10.0, "gdot_star": 2e-2},
    "contact": {"friction": 0.3},
    "integration": {"steps": 1500},
    "output": {"file": "base.h5", "series_interval": 10, "profile_bins": 4},
    "thermal": {"model": "lumped", "peclet": 1.0, "biot": 1.0, "conductivity": 1.0, "top_temperature": 400.0,
                "bottom_temperature": 300.0, "initial_profile": "linear", "fixed_region_thickness": 1e-3,
                "coupling_interval": 5},
    "radiation": {"model": "view_factor", "surface_points": 60, "emissivity": 0.8},
}
COLUMNS = ("pressure", "shear_stress", "friction_coefficient", "coordination", "q_cond_y", "q_conv_y", "q_trans",
           "q_rad_y", "q_tot_y", "q_cond_y_star", "q_conv_y_star", "q_rad_y_star", "q_tot_y_star")


def write_sweep(folder, axes, extra="", base=BASE, steps=None):
    scenes = folder / "scenes"
    scenes.mkdir(exist_ok=True)
    (scenes / "base.toml").write_text(tomli_w.dumps(base))
    fixed = {"integration.steps": steps} if steps else {}
    text = f'scene = "scenes/base.toml"\n{extra}\n' + tomli_w.dumps({"set": fixed, "axes": axes})
    path = folder / "sweep.toml"
    path.write_text(text)
    return path


def sweep_cli(*args, timeout=600, **kw):
    return subprocess.run([sys.executable, "-m", "pdem", "sweep", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, **kw)


def test_axes_expand_as_product_zip_and_spaces(tmp_path):
    path = write_sweep(tmp_path, {"gdot_star": [1e-3, 1e-2], "thermal.biot": {"logspace": [-2, 0, 3]}})
    sweep = load_sweep(path)
    assert len(sweep.points) == 6
    assert [p.values["thermal.biot"] for p in sweep.points[:3]] == pytest.approx([0.01, 0.1, 1.0])
    assert sweep.points[0].scene.derived.gdot_star == pytest.approx(1e-3)
    path = write_sweep(tmp_path, {"peclet": {"linspace": [1.0, 2.0, 3]}, "biot": [0.1, 0.2, 0.3]}, "zip = true")
    values = [(p.values["thermal.peclet"], p.values["thermal.biot"]) for p in load_sweep(path).points]
    assert values == [(1.0, 0.1), (1.5, 0.2), (2.0, 0.3)]
    path = write_sweep(tmp_path, {"gdot_star": [1e-3, 1e-2], "integration.steps": [100, 10],
                                  "volume_fraction": [0.4, 0.45, 0.5]},
                       'zip = ["gdot_star", "integration.steps"]')
    points = load_sweep(path).points
    assert len(points) == 6
    assert {(p.values["shear.gdot_star"], p.values["integration.steps"]) for p in points} == {(1e-3, 100), (1e-2, 10)}
    assert points[4].scene.integration.steps == 10 and points[4].scene.particles.volume_fraction == 0.45


@pytest.mark.parametrize("axes, extra, names", [
    ({"shear.gdot_star": [1e-2, 2.0]}, "", ["point 1", "shear.gdot_star"]),
    ({"contact.frictoin": [0.1]}, "", ["point 0", "contact.frictoin", "unknown key"]),
    ({"biot": {"logspace": [-2, 0]}}, "", ["axes.biot", "logspace"]),
    ({"peclet": [1.0, 2.0], "biot": [1.0]}, "zip = true", ["zip", "equal lengths"]),
    ({"peclet": [1.0]}, "colour = 3", ["colour", "unknown key"]),
])
def test_invalid_points_are_refused_before_anything_runs(tmp_path, axes, extra, names):
    path = write_sweep(tmp_path, axes, extra)
    result = sweep_cli(path, "--out", tmp_path / "out")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and all(n in lines[0] for n in names), result.stderr
    assert not (tmp_path / "out").exists()


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_three_point_sweep_with_two_jobs_tabulates_every_column(tmp_path):
    path = write_sweep(tmp_path, {"gdot_star": [1e-2, 2e-2, 4e-2]})
    out = tmp_path / "out"
    result = sweep_cli(path, "--jobs", 2, "--out", out)
    assert result.returncode == 0, result.stderr
    rows = read_csv(out / "table.csv")
    assert [r["point"] for r in rows] == ["p000", "p001", "p002"]
    for row in rows:
        assert row["status"].startswith("done") and int(row["steps"]) == 1500
        for name in COLUMNS:
            mean, err = float(row[f"{name}_mean"]), float(row[f"{name}_err"])
            assert math.isfinite(mean) and math.isfinite(err) and err >= 0, name
        for name in ("peclet", "biot", "pi1", "pi2", "gdot_star", "volume_fraction", "inertial_number"):
            assert math.isfinite(float(row[name])), name
        assert float(row["friction_coefficient_mean"]) == pytest.approx(
            abs(float(row["shear_stress_mean"])) / float(row["pressure_mean"]), rel=0.2)
    # the table agrees with each point's own averages and with the h5 twin
    res = pdem.open_results(out / "points" / "p001.h5")
    avg = res.average("q_cond_y_star")
    assert float(rows[1]["q_cond_y_star_mean"]) == pytest.approx(avg.mean, rel=1e-12)
    assert float(rows[1]["shear.gdot_star"]) == 2e-2 and float(rows[1]["gdot_star"]) == pytest.approx(2e-2)
    with h5py.File(out / "table.h5") as f:
        assert f["table/q_rad_y_star_mean"][1] == pytest.approx(float(rows[1]["q_rad_y_star_mean"]), rel=1e-12)
        assert "gdot_star" in f.attrs["sweep"]
    # a faster shear packs harder: the pressures rise with gdot* (fixed k_n: the rate rises)
    pressures = [float(r["pressure_star_mean"]) for r in rows]
    assert pressures[0] < pressures[2]
    # a second run finds every point done and runs nothing
    again = sweep_cli(path, "--jobs", 2, "--out", out)
    assert again.returncode == 0 and "3 of 3 points already done" in again.stderr
    # pdem average --json agrees with the table
    avg_json = json.loads(subprocess.run([sys.executable, "-m", "pdem", "average", out / "points" / "p000.h5", "--json"],
                                         capture_output=True, text=True, timeout=300).stdout)
    assert avg_json["pressure"]["mean"] == pytest.approx(float(rows[0]["pressure_mean"]), rel=1e-12)
    assert avg_json["pressure"]["start_step"] >= 0 and avg_json["pressure"]["error"] > 0
    assert avg_json["pressure"]["n_independent"] >= 1
    # a changed sweep does not silently reuse the old points
    changed = write_sweep(tmp_path, {"gdot_star": [1e-2, 2e-2, 4e-2]}, base={**BASE, "contact": {"friction": 0.5}})
    refused = sweep_cli(changed, "--out", out)
    assert refused.returncode == 2 and "other settings" in refused.stderr


def test_a_stopped_sweep_resumes_its_points_from_checkpoints(tmp_path):
    """SIGTERM to the sweep: the running points checkpoint and stop (exit 75); the next
    run resumes them and finishes with every series sample in place."""
    path = write_sweep(tmp_path, {"gdot_star": [1e-2, 2e-2]}, "checkpoint_minutes = 10", steps=40000)
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "pdem", "sweep", str(path), "--jobs", "2", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and not all(
            (out / "points" / f"p00{i}.h5.partial").exists() for i in range(2)):
        time.sleep(0.2)
    time.sleep(1.0)                    # inside the runs (past compilation)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=300)
    if proc.returncode == 0:
        pytest.skip("the points finished before the signal (a very fast machine)")
    assert proc.returncode == 75, err
    checkpoints = sorted(p.name for p in (out / "points").glob("*.ckpt-*.h5"))
    assert checkpoints, err
    result = sweep_cli(path, "--jobs", 2, "--out", out)
    assert result.returncode == 0, result.stderr
    for i in range(2):
        log = (out / "points" / f"p00{i}.log").read_text()
        steps = pdem.open_results(out / "points" / f"p00{i}.h5").series["step"]
        np.testing.assert_array_equal(steps, np.arange(0, 40001, 10))
        if f"p00{i}.h5.ckpt-" in " ".join(checkpoints):
            assert "--resume" in log
    rows = read_csv(out / "table.csv")
    assert all(r["status"].startswith("done") for r in rows)


@pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec")
def test_points_packed_on_sub_communicators_equal_local_runs(tmp_path):
    """mpiexec -n 2 with ranks = 1: two groups of one rank run a point each in one job;
    their series equal those of the points run as separate processes: the motion bit for
    bit, the heat fluxes to round-off (1e-13 relative seen: numpy's BLAS sums, e.g. the
    m c_p T v products of q_conv, may take another path in a process under mpiexec)."""
    path = write_sweep(tmp_path, {"gdot_star": [1e-2, 3e-2]}, steps=300)
    local = sweep_cli(path, "--jobs", 2, "--out", tmp_path / "local")
    assert local.returncode == 0, local.stderr
    packed = subprocess.run([MPIEXEC, "-n", "2", sys.executable, "-m", "pdem", "sweep", str(path), "--out",
                             str(tmp_path / "packed")], capture_output=True, text=True, timeout=600)
    assert packed.returncode == 0, packed.stderr
    assert "group 0" in packed.stderr and "group 1" in packed.stderr
    for i in range(2):
        a = pdem.open_results(tmp_path / "local" / "points" / f"p00{i}.h5")
        b = pdem.open_results(tmp_path / "packed" / "points" / f"p00{i}.h5")
        for key in ("pressure", "stress", "coordination"):
            np.testing.assert_array_equal(a.series[key], b.series[key], err_msg=key)
        for key in ("q_cond", "q_conv", "q_rad", "mean_temperature"):
            scale = np.max(np.abs(a.series[key]))
            np.testing.assert_allclose(b.series[key], a.series[key], rtol=0, atol=1e-11 * scale, err_msg=key)
    assert read_csv(tmp_path / "packed" / "table.csv")[1]["status"].startswith("done")


def test_slurm_array_job_script(tmp_path):
    path = write_sweep(tmp_path, {"gdot_star": [1e-2, 2e-2, 3e-2, 4e-2]}, "ranks = 2")
    out = tmp_path / "out"
    result = sweep_cli(path, "--out", out, "--slurm", "--time", "02:00:00")
    assert result.returncode == 0, result.stderr
    script = (out / "sweep.slurm").read_text()
    assert "#SBATCH --array=0-3" in script and "#SBATCH --ntasks=2" in script
    assert "#SBATCH --time=02:00:00" in script and "--signal=USR1@300" in script
    assert '--point "$SLURM_ARRAY_TASK_ID"' in script and "scontrol requeue" in script
    assert subprocess.run(["bash", "-n", str(out / "sweep.slurm")]).returncode == 0
    assert not (out / "points" / "p000.h5").exists()
    # what one array task runs: a single point, then the table
    one = sweep_cli(write_sweep(tmp_path, {"gdot_star": [1e-2, 2e-2]}, steps=200), "--out", out, "--point", 1)
    assert one.returncode == 0, one.stderr
    rows = read_csv(out / "table.csv")
    assert rows[0]["status"] == "pending" and rows[1]["status"].startswith("done")


def is_png(path):
    with open(path, "rb") as fh:
        return fh.read(8) == b"\x89PNG\r\n\x1a\n"


def test_plots_of_results_and_tables(tmp_path):
    path = write_sweep(tmp_path, {"gdot_star": [1e-2]}, steps=400)
    assert sweep_cli(path, "--out", tmp_path / "out").returncode == 0
    results = tmp_path / "out" / "points" / "p000.h5"
    run = subprocess.run([sys.executable, "-m", "pdem", "plot", results, "-o", tmp_path / "plots"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    import matplotlib.image
    for name in ("series.png", "profiles.png", "temperature_slice.png"):
        assert is_png(tmp_path / "plots" / name)
        assert matplotlib.image.imread(tmp_path / "plots" / name).shape[0] > 100
    # a table with a known power law: y = 3 x^1.5 with 2 % noise and error bars
    rng = np.random.default_rng(5)
    x = np.geomspace(1e-3, 1e-1, 8)
    rows = []
    for group in (1.0, 2.0):
        y = group * 3.0 * x ** 1.5 * (1 + 0.02 * rng.normal(size=len(x)))
        rows += [{"g": group, "x": a, "y_mean": b, "y_err": 0.02 * b} for a, b in zip(x, y)]
    table = tmp_path / "table.csv"
    with open(table, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    out = tmp_path / "fit.png"
    run = subprocess.run([sys.executable, "-m", "pdem", "plot", table, "--x", "x", "--y", "y", "--by", "g", "--logx",
                          "--logy", "--fit", "power", "-o", out], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert is_png(out)
    fits = [line for line in run.stdout.splitlines() if "95 % interval" in line]
    assert len(fits) == 2
    for line in fits:
        low, high = (float(v) for v in line.split("exponent ")[1].split(",")[0].split(" .. "))
        assert low < 1.5 < high and high - low < 0.1
    bad = subprocess.run([sys.executable, "-m", "pdem", "plot", table, "--x", "x", "--y", "nope", "-o", out],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "nope" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
