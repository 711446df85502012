"""Stability at the corners the scenes allow: each corner is a short run of a small sheared
box that either runs with finite series, temperatures inside the range of the initial,
boundary and fluid temperatures, the energy budget closed and no particle lost, or is
refused before it starts with one line naming the key (exit 2). The table of outcomes and
costs is in jobs/bench/README.md (python tests/test_extremes.py prints it)."""
import contextlib
import io
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
import tomli_w

from conftest import layered
from pdem.cli import main
from test_parallel import MPIEXEC

# 190 spheres, gdot* 1e-2, lumped heat between held regions at 300 / 400 K, grey radiation
BASE = {
    "particles": {"diameter": 1e-3, "density": 2500.0, "volume_fraction": 0.5, "seed": 2},
    "box": {"boundary": "lees_edwards", "size_in_diameters": [6, 6, 7]},
    "shear": {"rate": 10.0, "gdot_star": 1e-2},
    "contact": {"friction": 0.3},
    "integration": {"steps": 300},
    "output": {"series_interval": 10, "snapshot_interval": 150, "profile_bins": 4},
    "thermal": {"model": "lumped", "peclet": 1.0, "biot": 1.0, "conductivity": 1.0, "top_temperature": 400.0,
                "bottom_temperature": 300.0, "fixed_region_thickness": 1e-3},
}
RAD = {"radiation": {"model": "view_factor", "surface_points": 60, "emissivity": 1.0}}
RADIAL = {"thermal": {"model": "radial", "shells": 10}}

# name -> (layers, "runs" or the words the refusal must contain)
CORNERS = {
    "Bi 1e-5": ([{"thermal": {"biot": 1e-5}}], "runs"),
    "Bi 1e3 radial": ([RADIAL, {"thermal": {"biot": 1e3}}], "runs"),
    "Pe 1e-2": ([{"thermal": {"peclet": 1e-2}}], "runs"),
    "Pe 1e2 radial": ([RADIAL, {"thermal": {"peclet": 1e2}}], "runs"),
    "gdot* 1e-5": ([{"shear": {"gdot_star": 1e-5}, "thermal": {"coupling_interval": 200}}], "runs"),
    "gdot* 0.3": ([{"shear": {"gdot_star": 0.3}}], "runs"),
    "1 K": ([RAD, {"thermal": {"top_temperature": 1.0, "bottom_temperature": 0.5}}], "runs"),
    "3000 K radial": ([RAD, RADIAL, {"thermal": {"top_temperature": 3000.0, "bottom_temperature": 300.0}}], "runs"),
    "emissivity 0.05": ([RAD, {"radiation": {"emissivity": 0.05}, "thermal": {"top_temperature": 2000.0}}], "runs"),
    "Pi2 1e6": ([RAD, {"thermal": {"conductivity": 3e-6, "top_temperature": 2000.0, "bottom_temperature": 1000.0}}],
                "runs"),
    "phi 0.3": ([{"particles": {"volume_fraction": 0.3}}], "runs"),
    "phi 0.64": ([{"particles": {"volume_fraction": 0.64}}], "runs"),
    "phi 0.66": ([{"particles": {"volume_fraction": 0.66}}], ["particles.volume_fraction"]),
    "phi 0.64 tolerance 0.01": ([{"particles": {"volume_fraction": 0.64, "overlap_tolerance": 0.01}}], "runs"),
    "size ratio 10": ([{"particles": {"diameter": None, "size_distribution": "uniform", "min_diameter": 2e-4,
                                      "max_diameter": 2e-3, "volume_fraction": 0.45},
                        "box": {"size_in_diameters": [7, 7, 8]}}], "runs"),
    "restitution 0.14": ([{"contact": {"restitution": 0.14}}], "runs"),
    "restitution 1": ([{"contact": {"restitution": 1.0}}], "runs"),
    "friction 0": ([{"contact": {"friction": 0.0}}], "runs"),
    "friction 1": ([{"contact": {"friction": 1.0}}], "runs"),
    "shells 2": ([{"thermal": {"model": "radial", "shells": 2}}], "runs"),
    "shells 200": ([{"thermal": {"model": "radial", "shells": 200}}], "runs"),
    "restitution 0.05": ([{"contact": {"restitution": 0.05}}], ["contact.restitution"]),
    "walls Bi 1e3 radial": ([RADIAL, {"box": {"boundary": "walls"}, "thermal": {"biot": 1e3,
                                                                             "fixed_region_thickness": 0.0}}], "runs"),
}


def merged(layers):
    return layered(BASE, *layers)


def corner_scene(name):
    """The corner's tables, run long enough for at least 20 thermal steps."""
    import pdem
    from pdem.errors import SceneError
    tables = merged(CORNERS[name][0])
    try:
        th = pdem.load_scene(tomli_w.dumps(tables)).derived.thermal
    except SceneError:
        return tables                     # refused: the run says so
    if th is not None:
        tables["integration"]["steps"] = int(min(20000, max(300, 20 * th.interval)))
        tables["output"]["series_interval"] = max(1, tables["integration"]["steps"] // 30)
        tables["output"]["snapshot_interval"] = tables["integration"]["steps"] // 2
    return tables


def run_corner(tmp_path, name):
    path = tmp_path / "scene.toml"
    path.write_text(tomli_w.dumps(corner_scene(name)))
    out = tmp_path / "out.h5"
    err = io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(["run", str(path), "--out", str(out)])
    return code, err.getvalue(), out, time.perf_counter() - t0


def check_run(out, scene):
    with h5py.File(out) as f:
        series = {k: f["series"][k][()] for k in f["series"]}
        snaps = [f["snapshots"][s] for s in sorted(f["snapshots"], key=int)]
        counts = {len(s["id"]) for s in snaps}
        t_min = min(np.min(s["T"][()]) for s in snaps)
        t_max = max(np.max(s["T"][()]) for s in snaps)
    for key, values in series.items():
        if key == "radiation_escaping":      # NaN until the first view-factor update measures it
            values = values[np.argmax(np.isfinite(values)):]
        assert np.all(np.isfinite(values)), key
    assert len(counts) == 1, "particles lost"
    th = scene["thermal"]
    bounds = [v for v in (th.get("top_temperature"), th.get("bottom_temperature"), th.get("initial_temperature"),
                          th.get("fluid_temperature")) if v is not None]
    lo, hi = min(bounds), max(bounds)
    span = hi - lo
    assert lo - 1e-9 * span <= t_min and t_max <= hi + 1e-9 * span, (t_min, t_max, lo, hi)
    energy = np.abs(series["thermal_energy"]).max()
    assert np.abs(series["thermal_energy_residual"]).max() <= 1e-9 * energy
    # the thermal steps ran: heat went to the fluid or came through the held regions
    assert series["thermal_energy_transferred"][-1] != 0.0 or series["thermal_energy_boundary"][-1] != 0.0
    return series


@pytest.mark.parametrize("name", list(CORNERS))
def test_corner_runs_cleanly_or_is_refused_in_one_line(tmp_path, name):
    layers, expected = CORNERS[name]
    code, err, out, _ = run_corner(tmp_path, name)
    if expected == "runs":
        assert code == 0, err
        check_run(out, corner_scene(name))
    else:
        assert code == 2, err
        lines = [line for line in err.splitlines() if line.strip()]
        assert len(lines) == 1 and all(word in lines[0] for word in expected), err
        assert not out.exists() and not (tmp_path / "out.h5.partial").exists()


@pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec")
@pytest.mark.parametrize("name", ["3000 K radial", "gdot* 0.3", "Pi2 1e6"])
def test_corner_on_two_ranks(tmp_path, name):
    path = tmp_path / "scene.toml"
    path.write_text(tomli_w.dumps(corner_scene(name)))
    out = tmp_path / "out.h5"
    result = subprocess.run([MPIEXEC, "-n", "2", sys.executable, "-m", "pdem", "run", str(path), "--out", str(out)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    check_run(out, corner_scene(name))


if __name__ == "__main__":          # the table for jobs/bench/README.md
    import tempfile
    import pathlib
    print("| corner | steps | outcome | wall s |\n|---|---|---|---|")
    for name in CORNERS:
        with tempfile.TemporaryDirectory() as tmp:
            code, err, out, wall = run_corner(pathlib.Path(tmp), name)
            outcome = "runs" if code == 0 else f"refused (exit {code}): {err.strip().splitlines()[-1]}"
            print(f"| {name} | {corner_scene(name)['integration']['steps']} | {outcome} | {wall:.2f} |")
            sys.stdout.flush()
