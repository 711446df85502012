"""The model advisor on scenes made here (cold and hot, small and large Bi, dense and
loose): it recommends what their physics calls for; model = "auto" runs and records its
choice; `pdem info` shows the advice in one line."""
import copy
import json
import subprocess
import sys

import h5py
import tomli_w

import pdem
from pdem.advise import advise, load_table

BED = {
    "particles": {"diameter": 1e-3, "density": 2500.0, "volume_fraction": 0.58, "seed": 2},
    "box": {"boundary": "lees_edwards", "size_in_diameters": [6, 6, 7]},
    "shear": {"rate": 10.0, "gdot_star": 1e-2},
    "integration": {"steps": 200},
    "output": {"series_interval": 20, "snapshot_interval": 0, "profile_bins": 4},
    "thermal": {"model": "radial", "peclet": 1.0, "biot": 0.01, "conductivity": 1.0, "top_temperature": 110.0,
                "bottom_temperature": 100.0, "fixed_region_thickness": 1e-3},
}


def scene(**changes):
    tables = copy.deepcopy(BED)
    for key, value in changes.items():
        section, name = key.split("__")
        if value is None:
            tables[section].pop(name, None)
        else:
            tables.setdefault(section, {})[name] = value
    return pdem.load_scene(tomli_w.dumps(tables))


def test_cold_small_biot_bed_needs_lumped_and_no_radiation():
    """At 100 K radiation carries ~0.2 % (k_rad = 4 sigma T^3 d C ~ 2e-4 W/(m K) against
    q_conv* ~ 0.11 Pe); at room temperature these mm-sized, lambda = 1 particles would
    already pass 1 %, so the advisor keeps radiation there (tested below)."""
    advice = advise(scene())
    assert advice["thermal"]["model"] == "lumped"
    assert advice["radiation"]["model"] == "none"
    assert advice["thermal"]["expected_error"]["temperature"] <= 0.01
    for part in ("thermal", "radiation"):
        assert set(advice[part]) >= {"model", "shells", "coupling_interval", "cutoff", "surface_points",
                                     "view_factor_interval", "update_interval", "expected_error", "relative_cost",
                                     "reason"}
        assert advice[part]["reason"]


def test_large_biot_needs_shells_and_more_for_a_tighter_tolerance():
    loose = advise(scene(thermal__biot=10.0), tolerance=0.05)
    tight = advise(scene(thermal__biot=10.0), tolerance=0.005)
    assert loose["thermal"]["model"] == tight["thermal"]["model"] == "radial"
    assert tight["thermal"]["shells"] > loose["thermal"]["shells"] >= 2
    # the table it reads (cooling sphere against its series): the lumped surface error is
    # below 1 % for Bi <= 0.1 and above 5 % for Bi 1 ... 10
    rows = {r["biot"]: r["error"] for r in load_table()["cooling_sphere"] if r["knob"] == "thermal.model=lumped"
            and r["quantity"] == "cooling_sphere_T_surface"}
    assert max(e for bi, e in rows.items() if bi <= 0.1) < 0.01
    assert min(e for bi, e in rows.items() if 1.0 <= bi <= 10.0) > 0.05


def test_hot_bed_needs_radiation_and_a_loose_one_a_wider_cutoff():
    hot = advise(scene(thermal__top_temperature=1500.0, thermal__bottom_temperature=1000.0))
    assert hot["radiation"]["model"] == "view_factor"
    assert hot["radiation"]["cutoff"] >= 3
    loose = advise(scene(thermal__top_temperature=1500.0, thermal__bottom_temperature=1000.0,
                         particles__volume_fraction=0.4))
    assert loose["radiation"]["model"] == "view_factor"
    assert loose["radiation"]["cutoff"] > hot["radiation"]["cutoff"]
    fixed = advise(scene(thermal__top_temperature=1500.0, thermal__bottom_temperature=1000.0,
                         particles__volume_fraction=0.4, radiation__model="view_factor", radiation__cutoff=3.0))
    assert any("radiation.cutoff = 3.0" in w for w in fixed["warnings"])


def test_a_scene_without_thermal_keys_stays_without_thermal():
    advice = advise(scene(thermal__model=None, thermal__peclet=None, thermal__biot=None, thermal__conductivity=None,
                          thermal__top_temperature=None, thermal__bottom_temperature=None,
                          thermal__fixed_region_thickness=None))
    assert advice["thermal"]["model"] == "none" and advice["radiation"]["model"] == "none"


def test_model_auto_runs_and_records_its_choice(tmp_path):
    tables = copy.deepcopy(BED)
    tables["thermal"].update(model="auto", biot=10.0, top_temperature=1500.0, bottom_temperature=1000.0)
    tables["radiation"] = {"model": "auto", "surface_points": 60}
    path = tmp_path / "auto.toml"
    path.write_text(tomli_w.dumps(tables))
    out = tmp_path / "auto.h5"
    result = subprocess.run([sys.executable, "-m", "pdem", "run", str(path), "--out", str(out)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert "model = auto: advice" in result.stdout and "thermal radial" in result.stdout
    with h5py.File(out) as f:
        recorded = f.attrs["scene"]
        advice = json.loads(f.attrs["advice"])
    assert 'model = "radial"' in recorded and 'model = "view_factor"' in recorded and '"auto"' not in recorded
    assert advice["thermal"]["model"] == "radial" and advice["radiation"]["model"] == "view_factor"
    assert f"shells = {advice['thermal']['shells']}" in recorded
    assert "surface_points = 60" in recorded           # a key the scene fixed stays as given
    info = subprocess.run([sys.executable, "-m", "pdem", "info", str(path)], capture_output=True, text=True,
                          timeout=300)
    assert info.returncode == 0 and "# advice (tolerance 0.01): thermal radial" in info.stdout
    cli = subprocess.run([sys.executable, "-m", "pdem", "advise", str(path), "--json"], capture_output=True,
                         text=True, timeout=300)
    assert json.loads(cli.stdout)["thermal"]["shells"] == advice["thermal"]["shells"]
