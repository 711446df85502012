"""The Python API: the README example runs; pdem.Simulation gives what `pdem run` writes
(bit for bit: the CLI goes through it); on two ranks the owned particles add up and the
samples agree with one rank to round-off; open_results reads what was written."""
import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import tomli_w

import pdem
from conftest import ROOT
from test_parallel import MPIEXEC
from test_sweep import BASE

# the sweep tests' box (lumped heat, held regions, linear start) without radiation
SCENE = {**{k: v for k, v in BASE.items() if k != "radiation"}, "integration": {"steps": 300},
         "output": {"series_interval": 20, "snapshot_interval": 100, "profile_bins": 4}}


def test_readme_python_example_runs(tmp_path):
    text = open(os.path.join(ROOT, "README.md")).read()
    block = re.search(r"<!-- python api example -->\s*```python\n(.*?)\n```", text, re.S).group(1)
    os.symlink(os.path.join(ROOT, "jobs"), tmp_path / "jobs")
    result = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert "q_cond*,y =" in result.stdout and (tmp_path / "box.h5").exists()


def test_simulation_gives_what_pdem_run_writes(tmp_path):
    """Series and the last snapshot from pdem.Simulation (in memory) equal those of the
    results file of `pdem run` bit for bit; the linear start runs from T_bot to T_top."""
    path = tmp_path / "scene.toml"
    path.write_text(tomli_w.dumps(SCENE))
    out = tmp_path / "cli.h5"
    result = subprocess.run([sys.executable, "-m", "pdem", "run", str(path), "--out", str(out)],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    scene = pdem.load_scene(str(path))
    sim = pdem.Simulation(scene)
    start = sim.particles
    assert start.T.min() == pytest.approx(300.0) and start.T.max() == pytest.approx(400.0)
    slope = np.polyfit(start.x[:, 1], start.T, 1)[0]
    assert slope > 0
    sim.run(120)
    sim.run(180)                     # two calls make one run
    series = sim.series
    res = pdem.open_results(out)
    assert sorted(series) == sorted(res.series)
    for key in ("step", "pressure", "stress", "q_cond", "q_conv", "mean_temperature", "velocity_profile"):
        np.testing.assert_array_equal(series[key], res.series[key], err_msg=key)
    last = res.snapshots[300]
    order = np.argsort(sim.particles.ids)
    np.testing.assert_array_equal(sim.particles.x[order], last["x"])
    np.testing.assert_array_equal(sim.particles.T[order], last["T_vol"])
    assert sim.sample()["step"] == 300 and sim.sample()["pressure"] == res.series["pressure"][-1]
    with pytest.raises(ValueError):
        sim.particles.x[0, 0] = 1.0            # read-only views of the state
    assert res.scene.derived.n_particles == len(last["id"])
    assert sorted(res.snapshots) == [0, 100, 200, 300]
    avg = res.average("pressure")
    assert avg.n_samples + avg.start_index == len(res.series["step"]) and avg.error > 0
    # heat without radiation: no radiative flux, and q_tot is q_conv + q_cond over the same window
    everything = res.averages(start_step=100)
    assert everything["q_rad_y"].mean == 0.0 and everything["q_rad_y"].error == 0.0
    assert everything["q_tot_y"].mean == pytest.approx(everything["q_conv_y"].mean + everything["q_cond_y"].mean,
                                                       rel=1e-12)


def test_load_scene_takes_text_dicts_and_lists():
    text = tomli_w.dumps(SCENE)
    a = pdem.load_scene(text, overrides={"contact.friction": 0.1, "box.size_in_diameters": [6, 6, 8]})
    b = pdem.load_scene(text, overrides=["contact.friction=0.1", "box.size_in_diameters=[6, 6, 8]"])
    assert a.contact.friction == b.contact.friction == 0.1
    assert a.derived.n_particles == b.derived.n_particles
    default = pdem.load_scene()
    assert default.box.boundary == "lees_edwards"
    from pdem.errors import SceneError
    with pytest.raises(SceneError, match="contact.friction"):
        pdem.load_scene(text, overrides={"contact.friction": -1.0})


WORKER = """
import json, sys
import pdem
from decomposition import world
scene = pdem.load_scene(sys.argv[1])
sim = pdem.Simulation(scene)
sim.run(200)
p = sim.particles
comm, size, rank = world()
counts = comm.allgather(len(p.ids)) if comm is not None else [len(p.ids)]
row = sim.sample()
if rank == 0:
    print(json.dumps({"counts": counts, "pressure": row["pressure"], "q_cond": list(row["q_cond"]),
                      "mean_temperature": row["mean_temperature"]}))
"""


@pytest.mark.skipif(MPIEXEC is None, reason="no mpiexec")
def test_simulation_on_two_ranks_matches_one(tmp_path):
    path = tmp_path / "scene.toml"
    path.write_text(tomli_w.dumps(SCENE))
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    outs = []
    for command in ([sys.executable], [MPIEXEC, "-n", "2", sys.executable]):
        result = subprocess.run(command + [str(script), str(path)], capture_output=True, text=True, timeout=600,
                                cwd=ROOT)
        assert result.returncode == 0, result.stderr
        outs.append(json.loads(result.stdout.strip().splitlines()[-1]))
    one, two = outs
    assert len(two["counts"]) == 2 and sum(two["counts"]) == one["counts"][0] and min(two["counts"]) > 0
    for key in ("pressure", "mean_temperature"):
        assert two[key] == pytest.approx(one[key], rel=1e-10)
    np.testing.assert_allclose(two["q_cond"], one["q_cond"], rtol=1e-10, atol=1e-10 * abs(one["q_cond"][1]))
