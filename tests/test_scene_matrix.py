"""Every choice of every scene key runs: generated from pdem.scene.SCHEMA, so a choice
added there is run here too. Each (key, choice) gets a small valid scene (a few hundred
particles, 3 steps) from a recipe; a choice without a recipe gets the base scene plus
the choice (and test_every_choice_has_a_recipe fails until one is written). The choices
that touch communication run again on two ranks (mpiexec -n 2). Combinations that are
truly invalid are asserted as refusals, explicitly."""
import contextlib
import io
import json
import os
import shutil
import subprocess
import sys
import warnings

import h5py
import pytest
import tomli_w

from conftest import layered
from pdem.cli import main
from pdem.scene import SCHEMA

# a sheared box of about 190 spheres at phi = 0.4; 7 d along z leaves 2 slabs for the
# radiation halo (3 d + skin); k_n = 2.5 N/m with the rate gives gdot* = 0.01
BASE = {
    "particles": {"diameter": 1e-3, "density": 2500.0, "volume_fraction": 0.4, "seed": 2,
                  "velocity_fluctuation": 0.01},
    "box": {"boundary": "lees_edwards", "size_in_diameters": [6, 6, 7]},
    "shear": {"rate": 10.0},
    "contact": {"stiffness": 2.5, "friction": 0.3},
    "integration": {"steps": 3},
    "output": {"series_interval": 1, "snapshot_interval": 0, "profile_bins": 3},
}
NOT_SHEARED = {"shear": {"rate": None}}           # None removes a key (a periodic box is not sheared)
THERMAL = {"thermal": {"model": "lumped", "conductivity": 1.0, "heat_capacity": 800.0,
                       "heat_transfer_coefficient": 10.0, "fluid_temperature": 300.0,
                       "initial_temperature": 350.0, "coupling_interval": 1}}
FLUID = {"thermal": {"heat_transfer_coefficient": None, "fluid_conductivity": 0.026, "fluid_density": 1.2,
                     "fluid_viscosity": 1.8e-5, "fluid_heat_capacity": 1005.0, "slip_velocity": 0.5}}
RADIATION = {"radiation": {"model": "view_factor", "surface_points": 40, "emissivity": 0.7}}
START_FILE = "start.csv"
FROM_FILE = {"particles": {"file": START_FILE, "volume_fraction": None, "diameter": None, "seed": None,
                           "velocity_fluctuation": None}}


def merged(*layers):
    return layered(BASE, *layers)


# what a choice needs besides itself; every choice in SCHEMA has an entry (an empty one:
# the base scene holds all it needs)
RECIPES = {
    ("particles.arrangement", "random"): [],
    ("particles.arrangement", "lattice"): [],
    ("particles.arrangement", "file"): [FROM_FILE],
    ("particles.size_distribution", "monodisperse"): [],
    ("particles.size_distribution", "uniform"): [{"particles": {"diameter": None, "min_diameter": 0.9e-3,
                                                                "max_diameter": 1.1e-3}}],
    ("particles.size_distribution", "lognormal"): [{"particles": {"lognormal_sigma": 0.1}}],
    ("particles.size_distribution", "discrete"): [{"particles": {"diameter": None, "diameters": [0.9e-3, 1.1e-3],
                                                                 "number_fractions": [1.0, 1.0]}}],
    ("box.boundary", "lees_edwards"): [],
    ("box.boundary", "periodic"): [NOT_SHEARED],
    ("box.boundary", "walls"): [],
    ("decomposition.axis", "z"): [],
    ("decomposition.axis", "x"): [NOT_SHEARED, {"box": {"boundary": "periodic"}}],
    ("decomposition.axis", "y"): [{"box": {"boundary": "walls"}}],
    ("decomposition.balance_weight", "count"): [{"decomposition": {"balance_interval": 1}}],
    ("decomposition.balance_weight", "pairs"): [{"decomposition": {"balance_interval": 1}}],
    ("decomposition.balance_weight", "time"): [{"decomposition": {"balance_interval": 1}}],
    ("decomposition.ghost_transport", "auto"): [],
    ("decomposition.ghost_transport", "messages"): [],
    ("decomposition.snapshots", "gathered"): [],
    ("decomposition.snapshots", "per_rank"): [],
    ("thermal.model", "none"): [],
    ("thermal.model", "lumped"): [THERMAL],
    ("thermal.model", "radial"): [THERMAL, {"thermal": {"shells": 4}}],
    ("thermal.model", "auto"): [THERMAL],
    ("thermal.initial_profile", "uniform"): [THERMAL],
    ("thermal.initial_profile", "linear"): [THERMAL, {"thermal": {"initial_temperature": None, "top_temperature": 400.0,
                                                               "bottom_temperature": 300.0}}],
    ("thermal.nusselt", "fixed"): [THERMAL],
    ("thermal.nusselt", "ranz_marshall"): [THERMAL, FLUID],
    ("thermal.nusselt", "gunn"): [THERMAL, FLUID],
    ("radiation.model", "none"): [],
    ("radiation.model", "view_factor"): [THERMAL, RADIATION],
    # hot enough that the advice is view_factor; the cutoff fixed (the advised one is wider
    # than two slabs of this box allow): a fixed key stays as given
    ("radiation.model", "auto"): [THERMAL, RADIATION, {"thermal": {"initial_temperature": None,
                                                                    "top_temperature": 1500.0,
                                                                    "bottom_temperature": 1000.0},
                                                        "radiation": {"cutoff": 3.0}}],
    ("radiation.solid_angle", "fit"): [THERMAL, RADIATION],
    ("radiation.solid_angle", "exact"): [THERMAL, RADIATION],
    ("radiation.shadowing", "beams"): [THERMAL, RADIATION],
    ("radiation.shadowing", "points"): [THERMAL, RADIATION],
    ("radiation.reflection", "exact"): [THERMAL, RADIATION],
    ("radiation.reflection", "iterative"): [THERMAL, RADIATION],
}

CHOICES = [(f"{section}.{key}", choice) for section, keys in SCHEMA.items()
           for key, spec in keys.items() for choice in spec.choices]
# the choices whose code paths exchange messages between ranks
COMMUNICATION = [(key, choice) for key, choice in CHOICES
                 if key.startswith("decomposition.") or key in ("box.boundary", "thermal.model", "radiation.model",
                                                               "radiation.reflection")]


def scene_for(key, choice):
    section, name = key.split(".")
    return merged(*RECIPES.get((key, choice), []), {section: {name: choice}})


def write_scene(folder, tables):
    folder.mkdir(parents=True, exist_ok=True)
    if tables["particles"].get("arrangement") == "file":
        rows = ["id,x,y,z,vx,vy,vz,radius"]
        for k in range(27):          # 3 x 3 x 3 spheres 2 d apart, moving a little
            x, y, z = (1e-3 + 2e-3 * (k % 3), 1e-3 + 2e-3 * (k // 3 % 3), 1e-3 + 2e-3 * (k // 9))
            rows.append(f"{100 + k},{x!r},{y!r},{z!r},{0.01 * (k % 2)},0.0,{-0.01 * (k % 3 == 1)},0.0005")
        (folder / START_FILE).write_text("\n".join(rows) + "\n")
    path = folder / "scene.toml"
    path.write_text(tomli_w.dumps(tables))
    return path


def cli(argv):
    """pdem.cli.main in this process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with warnings.catch_warnings(), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        warnings.simplefilter("ignore", DeprecationWarning)
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


def assert_results(path, ranks):
    assert path.exists(), f"no results file {path}"
    assert not os.path.exists(str(path) + ".partial")
    with h5py.File(path) as f:
        assert f.attrs["n_ranks"] == ranks
        assert list(f["series/step"][()]) == [0, 1, 2, 3]
        assert sorted(f["snapshots"], key=int) == ["0", "3"]
        assert len(f["snapshots/3/id"]) > 0


def test_every_choice_has_a_recipe():
    missing = [f"{key}={choice}" for key, choice in CHOICES if (key, choice) not in RECIPES]
    assert not missing, f"add a recipe to RECIPES for {missing} (what a small valid scene with it needs)"
    stale = [f"{key}={choice}" for key, choice in RECIPES if (key, choice) not in CHOICES]
    assert not stale, f"recipes for choices SCHEMA no longer has: {stale}"


@pytest.mark.parametrize("key,choice", CHOICES, ids=[f"{k}={c}" for k, c in CHOICES])
def test_choice_runs_on_one_rank(tmp_path, key, choice):
    scene = write_scene(tmp_path, scene_for(key, choice))
    out = tmp_path / "results.h5"
    code, stdout, stderr = cli(["run", str(scene), "--out", str(out)])
    assert code == 0, stderr
    assert "done: 3 steps" in stdout
    assert_results(out, 1)
    if (key, choice) == ("decomposition.snapshots", "per_rank"):
        assert (tmp_path / "results.rank0000.h5").exists()


@pytest.mark.parametrize("rays", [32, 64, 128])
def test_every_beam_rays_value_runs(tmp_path, rays):
    """radiation.beam_rays takes a fixed set of values (its tuned lattices): each runs."""
    scene = write_scene(tmp_path, merged(THERMAL, RADIATION, {"radiation": {"shadowing": "beams", "beam_rays": rays}}))
    out = tmp_path / "results.h5"
    code, stdout, stderr = cli(["run", str(scene), "--out", str(out)])
    assert code == 0, stderr
    assert_results(out, 1)
    scene = write_scene(tmp_path / "bad", merged(THERMAL, RADIATION, {"radiation": {"shadowing": "beams", "beam_rays": 48}}))
    code, stdout, stderr = cli(["run", str(scene), "--out", str(tmp_path / "bad.h5")])
    assert code != 0 and "radiation.beam_rays" in stderr and "one of 32, 64, 128" in stderr
    assert not (tmp_path / "bad.h5").exists()


BIN = os.path.dirname(sys.executable)
MPIEXEC = shutil.which("mpiexec", path=BIN + os.pathsep + os.environ.get("PATH", ""))
_TWO_RANK_RUNS = {}      # scene text -> (result, results file): a scene shared by several choices runs once


@pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec: pip install mpich")
@pytest.mark.parametrize("key,choice", COMMUNICATION, ids=[f"{k}={c}" for k, c in COMMUNICATION])
def test_communicating_choice_runs_on_two_ranks(tmp_path_factory, key, choice):
    tables = scene_for(key, choice)
    given = {section: {k: v for k, v in table.items() if v != SCHEMA[section][k].default}
             for section, table in tables.items()}
    text = tomli_w.dumps({s: t for s, t in given.items() if t})      # defaults spelt out or not: one run
    if text not in _TWO_RANK_RUNS:
        folder = tmp_path_factory.mktemp("two_ranks")
        scene = write_scene(folder, tables)
        code, stdout, stderr = cli(["info", str(scene), "--json"])
        assert code == 0, stderr
        assert json.loads(stdout)["max_ranks"] >= 2, "the recipe's box is too short along the slab axis for 2 ranks"
        out = folder / "results.h5"
        result = subprocess.run([MPIEXEC, "-n", "2", sys.executable, "-m", "pdem.cli", "run", str(scene),
                                 "--out", str(out)], capture_output=True, text=True, timeout=300)
        _TWO_RANK_RUNS[text] = (result, out)
    result, out = _TWO_RANK_RUNS[text]
    assert result.returncode == 0, result.stderr[-3000:]
    assert "Traceback" not in result.stderr
    assert_results(out, 2)
    if tables.get("decomposition", {}).get("snapshots") == "per_rank":
        assert (out.parent / "results.rank0001.h5").exists()


# combinations that no scene may hold: (what, scene, key named, reason)
INVALID = [
    ("slabs along x with Lees-Edwards", merged({"decomposition": {"axis": "x"}}), "decomposition.axis", "along z"),
    ("slabs along y with Lees-Edwards", merged({"decomposition": {"axis": "y"}}), "decomposition.axis", "along z"),
    ("radiation without a thermal model", merged(RADIATION), "radiation.model", "needs a thermal model"),
    ("a Nusselt correlation without the fluid", merged(THERMAL, {"thermal": {"nusselt": "gunn",
                                                                             "heat_transfer_coefficient": None}}),
     "thermal.fluid_conductivity", "required with thermal.nusselt"),
    ("a fixed transfer coefficient beside a correlation", merged(THERMAL, FLUID, {"thermal": {"nusselt": "gunn",
                                                                                             "biot": 1.0}}),
     "thermal.biot", "comes from thermal.nusselt"),
    ("a file arrangement without a file", merged(FROM_FILE, {"particles": {"arrangement": "file", "file": None}}),
     "particles.file", "required with arrangement"),
    ("a file with generated sizes", merged(FROM_FILE, {"particles": {"arrangement": "file",
                                                                     "size_distribution": "lognormal"}}),
     "particles.size_distribution", "comes from particles.file"),
    ("a sheared periodic box", merged({"box": {"boundary": "periodic"}}), "shear.rate", "not sheared"),
    ("a lattice too coarse for the count", merged({"particles": {"arrangement": "lattice", "volume_fraction": 0.6}}),
     "particles.arrangement", "lattice sites"),
    ("uniform sizes without their range", merged({"particles": {"size_distribution": "uniform"}}),
     "particles.min_diameter", "required with size_distribution"),
    ("discrete sizes with a diameter", merged({"particles": {"size_distribution": "discrete", "diameters": [1e-3],
                                                             "number_fractions": [1.0]}}),
     "particles.diameter", "not used with size_distribution"),
]


@pytest.mark.parametrize("what,tables,key,reason", INVALID, ids=[case[0].replace(" ", "_") for case in INVALID])
def test_invalid_combination_is_refused(tmp_path, what, tables, key, reason):
    scene = write_scene(tmp_path, tables)
    out = tmp_path / "out" / "results.h5"
    out.parent.mkdir()
    code, stdout, stderr = cli(["run", str(scene), "--out", str(out)])
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1, stderr
    assert key in lines[0] and reason in lines[0], lines[0]
    assert os.listdir(out.parent) == []
