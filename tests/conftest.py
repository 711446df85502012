import os
import sys

import numpy as np
import pytest
import tomli_w

from decomposition import SerialDomain
from pdem.scene import load_scene
from pdem.simulation import Simulation
from pdem.particles import ParticleState

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCENES = os.path.join(ROOT, "jobs", "scenes")


def layered(base, *layers):
    """A copy of the scene tables `base` with each layer's keys set (None removes a key);
    empty sections dropped."""
    import copy
    scene = copy.deepcopy(base)
    for layer in layers:
        for section, table in layer.items():
            target = scene.setdefault(section, {})
            for key, value in table.items():
                if value is None:
                    target.pop(key, None)
                else:
                    target[key] = value
    return {section: table for section, table in scene.items() if table}


def scene_from(tables, overrides=()):
    """A validated scene from a dict of tables (as a TOML file would give)."""
    return load_scene(text=tomli_w.dumps(tables), overrides=overrides)


def simulation(tables, x=None, v=None, radius=None, density=None, omega=None):
    """A Simulation of `tables`; with x given, those particles replace the generated ones."""
    scene = scene_from(tables)
    state = None
    if x is not None:
        state = ParticleState(np.array(x, float), np.array(v, float), np.array(radius, float),
                              density if density is not None else scene.derived.density, omega)
    return Simulation(scene, SerialDomain(), state=state)


def write_state_file(path, state, box, temperature=None, order=None):
    """A start state as a particle file, chosen by the extension: .csv (id, x..radius,
    spins, T), .h5 (the same as columns), .data (LAMMPS atom style sphere with a
    Velocities section; density 2500). Rows in `order` (default as given); values
    written exactly (repr / float64)."""
    import h5py
    order = np.arange(len(state.radius)) if order is None else np.asarray(order)
    columns = {"id": state.ids[order], "x": state.x[order, 0], "y": state.x[order, 1], "z": state.x[order, 2],
               "vx": state.v[order, 0], "vy": state.v[order, 1], "vz": state.v[order, 2],
               "wx": state.omega[order, 0], "wy": state.omega[order, 1], "wz": state.omega[order, 2],
               "radius": state.radius[order]}
    if temperature is not None:
        columns["T"] = np.asarray(temperature)[order]
    path = str(path)
    if path.endswith(".csv"):
        names = list(columns)
        rows = zip(*(columns[name].tolist() for name in names))
        with open(path, "w") as fh:
            fh.write(",".join(names) + "\n" + "".join(",".join(repr(v) for v in row) + "\n" for row in rows))
    elif path.endswith(".h5"):
        with h5py.File(path, "w") as f:
            for name, values in columns.items():
                f[name] = values
    else:
        lines = ["LAMMPS data file", "", f"{len(order)} atoms", "1 atom types", ""]
        lines += [f"0.0 {float(box[k])!r} {a}lo {a}hi" for k, a in enumerate("xyz")]
        lines += ["", "Atoms # sphere", ""]
        lines += [f"{i + 1} 1 {2 * r!r} 2500.0 {x!r} {y!r} {z!r} 0 0 0" for i, r, x, y, z in
                  zip(columns["id"].tolist(), columns["radius"].tolist(), columns["x"].tolist(),
                      columns["y"].tolist(), columns["z"].tolist())]
        lines += ["", "Velocities", ""]
        lines += [f"{i + 1} {a!r} {b!r} {c!r} {p!r} {q!r} {s!r}" for i, a, b, c, p, q, s in
                  zip(*(columns[k].tolist() for k in ("id", "vx", "vy", "vz", "wx", "wy", "wz")))]
        with open(path, "w") as fh:
            fh.write("\n".join(lines) + "\n")
    return path
