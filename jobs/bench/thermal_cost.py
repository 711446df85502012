#!/usr/bin/env python
"""The speed/accuracy table of the thermal models, printed as one JSON object.

Cost: the peers' sheared box (throughput.py's scene, Pe = 1, Bi = 1, held regions)
run with DEM only, lumped, and radial with 3, 5, 10, 20, 40 shells, interleaved,
at the default coupling interval; overhead = extra wall time / DEM-only wall time.
Accuracy: the cooling sphere (Appendix C) against the analytic series: largest
error of (T - T_f)/(T0 - T_f) over the shells and of the volume mean, at t = 2, 5,
8, 10 s.

    python jobs/bench/thermal_cost.py --data /tmp/peers-run/prep.data
"""
import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
from scipy.optimize import brentq

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from throughput import scene_text  # noqa: E402,F401  (the peers' scene with its thermal section)


def timed(text, warmup, steps):
    from decomposition import SerialDomain
    from pdem.scene import load_scene
    from pdem.simulation import Simulation
    scene = load_scene(text=text)
    sim = Simulation(scene, SerialDomain())
    sim.run(warmup)
    t0 = time.perf_counter()
    sim.run(steps)
    wall = time.perf_counter() - t0
    interval = scene.derived.thermal.interval if scene.derived.thermal else None
    return wall, interval


def sphere_theta(rstar, fo, bi, count=80):
    f = lambda z: 1.0 - z / np.tan(z) - bi
    z = np.array([brentq(f, (k - 1) * np.pi + 1e-13, k * np.pi - 1e-13, xtol=1e-15) for k in range(1, count + 1)])
    c = 4.0 * (np.sin(z) - z * np.cos(z)) / (2.0 * z - np.sin(2.0 * z))
    shells = (c * np.exp(-z ** 2 * fo) * np.sinc(np.outer(rstar, z) / np.pi)).sum(axis=1)
    mean = float((c * np.exp(-z ** 2 * fo) * 3 * (np.sin(z) - z * np.cos(z)) / z ** 3).sum())
    return shells, mean


def cooling_accuracy(model, shells):
    from decomposition import SerialDomain
    from pdem.scene import load_scene
    from pdem.simulation import Simulation
    path = os.path.join(HERE, "..", "scenes", "cooling_sphere.toml")
    sets = [f"thermal.model={model!r}"] + ([f"thermal.shells={shells}"] if model == "radial" else [])
    sim = Simulation(load_scene(path, sets), SerialDomain())
    R, a, bi = 5e-3, 1.0 / (1000 * 300), 100 * 5e-3 / 1.0
    worst_shell = worst_mean = 0.0
    for t in (2, 5, 8, 10):
        sim.run(int(round(t / sim.dt)) - sim.step_count)
        fields = sim.thermal.snapshot_fields(sim)
        exact, exact_mean = sphere_theta(sim.thermal.shell_radii(), a * t / R ** 2, bi)
        worst_shell = max(worst_shell, float(np.max(np.abs((fields["T"][0] - 300) / 500 - exact))))
        worst_mean = max(worst_mean, abs((fields["T_vol"][0] - 300) / 500 - exact_mean))
    return worst_shell, worst_mean


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", help="the peers' prep.data (else a packing of --n particles)")
    parser.add_argument("--n", type=int, default=10976)
    parser.add_argument("--warmup", type=int, default=300)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args()
    # at the default coupling interval, and every DEM step (interval 1: the worst case)
    variants = [("none", 0, None), ("lumped", 1, None)] + [("radial", k, None) for k in (3, 5, 10, 20, 40)]
    variants += [("lumped", 1, 1), ("radial", 10, 1)]
    walls = {v: [] for v in variants}
    intervals = {}
    for _ in range(args.reps):            # interleaved, so drifts of the machine hit all alike
        for variant in variants:
            model, shells, every = variant
            wall, interval = timed(scene_text(args.data, args.n, model, max(shells, 2), every), args.warmup, args.steps)
            walls[variant].append(wall)
            intervals[variant] = interval
    base = statistics.median(walls[("none", 0, None)])
    rows = []
    for variant in variants:
        model, shells, every = variant
        wall = statistics.median(walls[variant])
        row = {"model": model, "shells": shells, "coupling_interval": intervals[variant],
               "interval_is_default": every is None, "wall_seconds": wall, "overhead_vs_dem": wall / base - 1.0}
        if model != "none" and every is None:
            row["cooling_sphere_max_error"], row["cooling_sphere_mean_error"] = cooling_accuracy(model, shells)
        rows.append(row)
    json.dump({"scene": "peers' sheared box + Pe = 1, Bi = 1, held regions", "steps": args.steps,
               "reps": args.reps, "models": rows}, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
