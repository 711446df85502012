"""The command line: scenes validated, bad input refused with exit 2 and the key named."""
import json
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import ROOT, SCENES

PDEM = [sys.executable, "-m", "pdem.cli"]


def pdem(*args, cwd=None):
    return subprocess.run(PDEM + list(args), capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.mark.parametrize("name", sorted(f[:-5] for f in os.listdir(SCENES) if f.endswith(".toml")))
def test_shipped_scenes_validate(name):
    result = pdem("validate", os.path.join(SCENES, name + ".toml"))
    assert result.returncode == 0, result.stderr
    assert "ok" in result.stdout


def test_info_json_has_derived_quantities_and_groups():
    result = pdem("info", os.path.join(SCENES, "sheared_box.toml"), "--json")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    for key in ("dt", "t_contact", "k_n", "eta_n", "n_particles", "box", "shear_rate", "halo_width", "models", "groups"):
        assert key in info
    g = info["groups"]
    assert abs(g["phi"] - 0.58) < 0.002 and g["gdot_star"] == pytest.approx(1e-3)
    assert g["restitution"] == 0.9 and g["friction"] == 0.1
    # k_n = rho gamma^2 d^3 / gdot*^2 (3.16) and dt = t_co / 64 (Table 3.5)
    assert info["k_n"] == pytest.approx(2500.0 * 10.0 ** 2 * 1e-9 / 1e-6)
    assert info["dt"] == pytest.approx(info["t_contact"] / 64)
    assert info["box"] == pytest.approx([0.015] * 3)
    assert "lees_edwards" in info["models"]


def test_set_overrides_are_parsed_as_toml():
    result = pdem("info", os.path.join(SCENES, "sheared_box.toml"), "--json",
                  "--set", "contact.friction=0.3", "--set", "box.boundary=walls",
                  "--set", "thermal.fixed_region_thickness=0.0")
    info = json.loads(result.stdout)
    assert info["groups"]["friction"] == 0.3 and info["boundary"] == "walls"


BAD = [
    (["--set", "contact.frction=0.3"], "contact.frction", "unknown key"),
    (["--set", "contact.friction='high'"], "contact.friction", "must be a number"),
    (["--set", "contact.restitution=1.5"], "contact.restitution", "must be in"),
    (["--set", "particles.volume_fraction=0.7"], "particles.volume_fraction", "must be in"),
    (["--set", "box.boundary=spherical"], "box.boundary", "choices are"),
    (["--set", "integration.steps=1.5"], "integration.steps", "must be an integer"),
    (["--set", "thermo.model=1"], "thermo", "unknown section"),
    (["--set", "integration.time_step=1.0"], "integration.time_step", "t_contact/5"),
    (["--set", "shear.rate=3.0", "--set", "contact.stiffness=5.0"], "shear.gdot_star", "over-determined"),
]


@pytest.mark.parametrize("args,key,reason", BAD)
def test_bad_scene_exits_2_naming_the_key_and_keeps_output(tmp_path, args, key, reason):
    out = tmp_path / "kept.h5"
    out.write_bytes(b"earlier results")
    result = pdem("run", os.path.join(SCENES, "sheared_box.toml"), "--out", str(out), *args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert key in lines[0] and reason in lines[0]
    assert out.read_bytes() == b"earlier results"
    assert sorted(os.listdir(tmp_path)) == ["kept.h5"]


def test_missing_scene_and_bad_toml(tmp_path):
    result = pdem("validate", str(tmp_path / "nothere.toml"))
    assert result.returncode == 2 and "file not found" in result.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[contact\nfriction = 0.1\n")
    result = pdem("validate", str(bad))
    assert result.returncode == 2 and "not valid TOML" in result.stderr and "Traceback" not in result.stderr


def test_default_run_writes_results_and_xdmf(tmp_path):
    result = pdem("run", "--steps", "300", cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "done: 300 steps" in result.stdout
    path = tmp_path / "pdem_results.h5"
    assert path.exists() and (tmp_path / "pdem_results.xdmf").exists()
    with h5py.File(path) as f:
        for key in ("step", "time", "kinetic_energy", "pressure", "stress", "n_contacts", "coordination",
                    "velocity_profile"):
            assert key in f["series"]
        n = f["series/step"].shape[0]
        assert f["series/stress"].shape == (n, 3, 3)
        assert list(f["series/step"][:]) == [0, 100, 200, 300]
        snaps = sorted(f["snapshots"], key=int)
        assert snaps == ["0", "300"]
        last = f["snapshots/300"]
        assert last["x"].shape == (len(last["id"]), 3)
        assert sorted(last["id"][:]) == list(last["id"][:])
        assert last.attrs["time"] == pytest.approx(f["series/time"][-1])
        assert f.attrs["n_ranks"] == 1 and f.attrs["pdem_version"]
        assert "steps = 300" in f.attrs["scene"]
    xdmf = (tmp_path / "pdem_results.xdmf").read_text()
    assert "pdem_results.h5:/snapshots/300/x" in xdmf and 'TopologyType="Polyvertex"' in xdmf


def test_scene_attribute_reproduces_the_run(tmp_path):
    """The stored scene text is a complete scene: running it again gives the same particles."""
    assert pdem("run", "--steps", "200", "--out", "a.h5", cwd=tmp_path).returncode == 0
    with h5py.File(tmp_path / "a.h5") as f:
        (tmp_path / "again.toml").write_text(f.attrs["scene"])
        x_a = f["snapshots/200/x"][()]
    assert pdem("run", "again.toml", "--out", "b.h5", cwd=tmp_path).returncode == 0
    with h5py.File(tmp_path / "b.h5") as f:
        assert (f["snapshots/200/x"][()] == x_a).all()


def test_two_particle_collision_scene_rebounds_with_restitution(tmp_path):
    """End to end: the shipped scene, through `pdem run`, read back from the HDF5 file."""
    for e in (0.5, 0.9):
        out = tmp_path / f"c{e}.h5"
        result = pdem("run", os.path.join(SCENES, "two_particle_collision.toml"), "--out", str(out),
                      "--set", f"contact.restitution={e}")
        assert result.returncode == 0, result.stderr
        with h5py.File(out) as f:
            last = max(f["snapshots"], key=int)
            v0 = f["snapshots/0/v"][:, 0]
            v1 = f[f"snapshots/{last}/v"][:, 0]
            touching = f["series/n_contacts"][:]
        assert touching.max() == 1 and touching[-1] == 0        # they met and parted
        assert abs((v1[1] - v1[0]) / (v0[0] - v0[1]) - e) < 1e-3


@pytest.mark.parametrize("gdot_star", [1e-4, 1e-1])
def test_sheared_box_stays_bounded_at_the_extremes_of_gdot_star(tmp_path, gdot_star):
    """Table 3.4's range: stiff (1e-4) and soft (1e-1) particles; 2000 steps stay finite,
    with overlaps a small (stiff) or moderate (soft) fraction of d."""
    out = tmp_path / "x.h5"
    result = pdem("run", "--steps", "2000", "--out", str(out), "--set", f"shear.gdot_star={gdot_star}",
                  "--set", "output.snapshot_interval=500")
    assert result.returncode == 0, result.stderr
    with h5py.File(out) as f:
        ke = f["series/kinetic_energy_translational"][:]
        assert np.all(np.isfinite(ke)) and ke.max() < 10 * ke[0]
        elastic = f["series/elastic_energy"][:]
        assert np.all(elastic >= 0)
        x = f["snapshots/2000/x"][()]
        assert np.all((x >= 0) & (x < 8e-3))


def test_info_reports_thermal_groups_and_derives_cp_and_alpha_from_them():
    result = pdem("info", os.path.join(SCENES, "sheared_box.toml"), "--json", "--set", "thermal.peclet=0.01",
                  "--set", "thermal.biot=25.0")
    assert result.returncode == 0, result.stderr
    info = json.loads(result.stdout)
    g, th = info["groups"], info["thermal"]
    assert g["Pe"] == pytest.approx(0.01) and g["Bi"] == pytest.approx(25.0) and g["Pi1"] == pytest.approx(0.01 / 25)
    d, rho, gamma, lam = 1e-3, 2500.0, 10.0, 1.0
    assert th["heat_capacity"] == pytest.approx(0.01 * lam / ((d / 2) ** 2 * gamma * rho))     # (3.20)
    assert th["heat_transfer_coefficient"] == pytest.approx(25.0 * lam / d)                     # (3.21)
    assert th["fluid_temperature"] == 350.0                                                     # (T_top + T_bot)/2
    assert th["coupling_interval"] >= 1 and "thermal_radial" in info["models"]


def test_thermal_keys_without_a_model_are_refused():
    result = pdem("validate", os.path.join(SCENES, "sheared_box.toml"), "--set", "thermal.model=none")
    assert result.returncode == 2 and "thermal.conductivity" in result.stderr and "thermal.model = 'none'" in result.stderr


def test_two_spheres_scene_heats_at_sigma_f_a_delta_t4(tmp_path):
    """The verification scene from the command line: start temperatures from the T
    column, 20 thermal steps of 1 ms; the energy sphere 1 gains is the integral of
    sigma F A (T0^4 - T1^4) (trapezoid over the run: the temperatures move 0.2 K)."""
    from radiation import view_factors
    out = tmp_path / "two.h5"
    result = pdem("run", os.path.join(SCENES, "two_spheres.toml"), "--steps", "20", "--out", str(out))
    assert result.returncode == 0, result.stderr
    with h5py.File(out) as f:
        first, last = f["snapshots/0"], f["snapshots/20"]
        assert list(first["id"][()]) == [0, 1]
        t0, t1 = first["T_vol"][()], last["T_vol"][()]
        assert list(t0) == [1000.0, 300.0]
    r, sigma = 5e-4, 5.670374419e-8
    F = view_factors([[0.004, 0.005, 0.005], [0.0055, 0.005, 0.005]], [r, r], cutoff=5e-3)[0, 1]
    area, capacity = 4 * np.pi * r ** 2, 1000.0 * 4 / 3 * np.pi * r ** 3 * 1000.0
    rate = lambda t: sigma * F * area * (t[0] ** 4 - t[1] ** 4)
    gained = capacity * (t1[1] - t0[1])
    assert gained == pytest.approx(0.5 * (rate(t0) + rate(t1)) * 0.020, rel=1e-3)
    assert capacity * (t0[0] - t1[0]) == pytest.approx(gained, rel=1e-12)     # what one loses the other gains


def test_a_bad_start_temperature_is_refused(tmp_path):
    bad = tmp_path / "hot.csv"
    bad.write_text("x,y,z,vx,vy,vz,radius,T\n0.004,0.005,0.005,0,0,0,0.0005,-5\n0.0055,0.005,0.005,0,0,0,0.0005,300\n")
    scene = (open(os.path.join(SCENES, "two_spheres.toml")).read()
             .replace('file = "two_spheres.csv"', f'file = "{bad}"'))
    path = tmp_path / "scene.toml"
    path.write_text(scene)
    result = pdem("validate", str(path))
    assert result.returncode == 2
    assert "particles.file" in result.stderr and "temperature" in result.stderr
