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
