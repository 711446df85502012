#!/usr/bin/env python
"""The speed/accuracy table of radiation, printed as one JSON object.

Cost: jobs/scenes/radiation_shear.toml (3,738 particles, Lees-Edwards, radial
thermal model with 10 shells, 300-1000 K, eps = 1) with radiation off (the
baseline: a sheared-box step with thermal on) and on: the beams (the default
shadowing) with 32, 64, 128 lines, the surface points with N_p = 100, 400, 1,600,
10,000 at the default intervals, several update and view-factor intervals at
N_p = 400, and grey particles (eps = 0.7) with the exact and the iterative
reflection. Variants run interleaved `--reps` times; overhead = median wall time /
median baseline wall time - 1. `--only NAME ...` runs the baseline and the named
variants.

Accuracy, for every variant:
- view factors against Monte-Carlo ray tracing (tests/raytrace.py, independent of
  the marking): two spheres at gaps S = 0, 0.5, 1, 2, 4 (largest relative error)
  and the central particle of a phi = 0.58 bed (summed absolute error over its
  neighbours, and its row sum against the traced one);
- staleness: after every thermal step of a run like the timed one, the pair factors
  in use against fresh ones at the current positions (sum |AF_used - AF_fresh| /
  sum AF_fresh) and the black heat rates they give at the current temperatures
  (Euclidean norm of the difference over that of the fresh rates); mean and largest;
- reflection: the iterative heat rates against the exact ones (largest error over
  the largest rate).

    python jobs/bench/radiation_cost.py [--steps 4060] [--reps 3] [--only "beams=64" "N_p=400"]
"""
import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "tests"))

from raytrace import ray_trace, ray_trace_in_periodic_bed  # noqa: E402

SCENE = os.path.join(ROOT, "jobs", "scenes", "radiation_shear.toml")
RAYS = 2_000_000


def make(sets):
    from decomposition import SerialDomain
    from pdem.scene import load_scene
    from pdem.simulation import Simulation
    return Simulation(load_scene(SCENE, list(sets)), SerialDomain())


def timed(sets, warmup, steps):
    sim = make(sets)
    sim.run(warmup)
    t0 = time.perf_counter()
    sim.run(steps)
    return time.perf_counter() - t0, sim


def black_rates(rad, T_surface, n):
    """sum_j AF_ij sigma (T_j^4 - T_i^4) of the owned particles with the pairs in use."""
    from radiation.pair_system import gather_pairs
    emission = 5.670374419e-8 * T_surface ** 4
    gathered = np.empty(len(emission))
    gather_pairs(rad.pairs[0], rad.pairs[1], rad.pairs[2], emission, n, gathered)
    return gathered[:n] - rad.seen * emission[:n]


def staleness(sim):
    """Pair factors in use against fresh ones at the current positions: sum |AF_used -
    AF_fresh| / sum AF_fresh, and the same for the black heat rates at the current
    temperatures (|q_used - q_fresh| / |q_fresh|, Euclidean). The run is left as it was."""
    rad, n = sim.thermal.radiation, sim.state.n_owned
    kept = (rad.pairs, rad.stored, rad.seen, rad.escaping)
    used = dict(zip(rad._keys(sim.state.ids, rad.pairs[0], rad.pairs[1]).tolist(), rad.pairs[2].tolist()))
    q_used = black_rates(rad, sim.thermal.T_surface, n)
    rad._pair_factors(sim)
    fresh = dict(zip(rad._keys(sim.state.ids, rad.pairs[0], rad.pairs[1]).tolist(), rad.pairs[2].tolist()))
    q_fresh = black_rates(rad, sim.thermal.T_surface, n)
    rad.pairs, rad.stored, rad.seen, rad.escaping = kept
    difference = sum(abs(used.get(k, 0.0) - fresh.get(k, 0.0)) for k in set(used) | set(fresh))
    return difference / sum(fresh.values()), float(np.linalg.norm(q_used - q_fresh) / np.linalg.norm(q_fresh))


def staleness_over_run(sets, warmup, steps):
    """Mean and largest staleness after every thermal step of a run like the timed one."""
    sim = make(sets)
    sim.run(warmup)
    pair_errors, rate_errors = [], []
    thermal_step = sim.thermal.step

    def measured(s):           # right after each thermal step, before any rebuild reorders
        thermal_step(s)
        pair_error, rate_error = staleness(s)
        pair_errors.append(pair_error)
        rate_errors.append(rate_error)

    sim.thermal.step = measured
    sim.run(steps)
    return {"stale_pair_factor_error_mean": float(np.mean(pair_errors)), "stale_pair_factor_error_max": max(pair_errors),
            "stale_heat_rate_error_mean": float(np.mean(rate_errors)), "stale_heat_rate_error_max": max(rate_errors)}


def two_sphere_error(shading, references):
    from radiation import view_factors
    worst = 0.0
    for gap, reference in references.items():
        F = view_factors([[0, 0, 0], [1.0 + 0.5 * gap, 0, 0]], [0.5, 0.5], cutoff=10.0, **shading)[0, 1]
        worst = max(worst, abs(F / reference - 1.0))
    return worst


def bed_reference():
    """The central particle of a phi = 0.58 periodic bed and its traced row."""
    from pdem.box import Box
    from pdem.scene import load_scene
    from pdem.simulation import initial_state
    scene = load_scene(text='[particles]\nvolume_fraction = 0.58\ndiameter = 1.0\ndensity = 1.0\nseed = 2\n'
                            '[box]\nboundary = "periodic"\nsize_in_diameters = [7, 7, 7]\n[contact]\nstiffness = 1e4\n')
    state = initial_state(scene, Box(scene.derived.box, "periodic"))
    x, r, L = state.x, state.radius, np.array(scene.derived.box)
    i = int(np.argmin(np.linalg.norm(x - L / 2, axis=1)))
    return x, r, L, i, ray_trace_in_periodic_bed(x, r, L, i, RAYS)


def bed_error(shading, bed):
    from radiation import view_factors
    x, r, L, i, reference = bed
    row = view_factors(x, r, box=L, **shading)[i].toarray().ravel()
    return float(np.abs(row - reference).sum()), float(row.sum() - reference.sum())


def reflection_error(sets):
    """Largest difference of the heat rates of one radiation update, iterative vs exact."""
    rates = {}
    for reflection in ("exact", "iterative"):
        sim = make([s for s in sets if not s.startswith("radiation.reflection=")] + [f"radiation.reflection='{reflection}'"])
        n = sim.state.n_owned
        sim.thermal.T[:] = np.random.default_rng(3).uniform(300.0, 1000.0, size=(n, 1))
        sim.thermal.T_surface[:n] = sim.thermal.T[:, -1]
        sim.thermal.step(sim)
        rates[reflection] = sim.thermal.radiation.q_rad.copy()
        if reflection == "iterative":
            bounces = sim.thermal.radiation.iterations
        else:
            sweeps = sim.thermal.radiation.iterations
    error = float(np.abs(rates["iterative"] - rates["exact"]).max() / np.abs(rates["exact"]).max())
    return error, bounces, sweeps


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--steps", type=int, default=4060, help="DEM steps timed (406 per thermal step here)")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--only", nargs="+", default=None, help="variants to run beside the baseline")
    args = parser.parse_args()
    points = "radiation.shadowing='points'"
    variants = [("baseline", ["radiation.model='none'"])]
    variants += [(f"beams={k}", ["radiation.shadowing='beams'", f"radiation.beam_rays={k}"]) for k in (32, 64, 128)]
    variants += [(f"N_p={p}", [points, f"radiation.surface_points={p}"]) for p in (100, 400, 1600, 10000)]
    variants += [(f"N_p=400 update={u} view_factors={v}", [points, "radiation.surface_points=400",
                                                          f"radiation.update_interval={u}",
                                                          f"radiation.view_factor_interval={v}"])
                 for u, v in ((1, 1), (1, 3), (1, 5), (1, 30), (5, 1))]
    variants += [(f"eps=0.7 {how}", ["radiation.emissivity=0.7", f"radiation.reflection='{how}'"])
                 for how in ("exact", "iterative")]
    if args.only:
        variants = [(name, sets) for name, sets in variants if name == "baseline" or name in args.only]
    walls = {name: [] for name, _ in variants}
    last = {}
    for _ in range(args.reps):            # interleaved: drifts of the machine hit all alike
        for name, sets in variants:
            wall, sim = timed(sets, args.warmup, args.steps)
            walls[name].append(wall)
            last[name] = sim
    references = {gap: ray_trace([[0, 0, 0], [1.0 + 0.5 * gap, 0, 0]], [0.5, 0.5], 0, RAYS)[1]
                  for gap in (0.0, 0.5, 1.0, 2.0, 4.0)}
    bed = bed_reference()
    base = statistics.median(walls["baseline"])
    rows = []
    for name, sets in variants:
        sim = last[name]
        wall = statistics.median(walls[name])
        row = {"variant": name, "wall_seconds": wall, "cost_vs_thermal_step": wall / base,
               "coupling_interval": sim.thermal.interval, "thermal_steps": sim.thermal.steps}
        if name != "baseline":
            rad = sim.thermal.radiation
            if rad.shadowing == "points":
                shading = {"shadowing": "points", "surface_points": len(rad.points[0])}
            else:
                shading = {"shadowing": "beams", "beam_rays": rad.beam_rays}
            row.update({**shading, "update_interval": rad.update_interval,
                        "view_factor_interval": rad.view_factor_interval, "emissivity": rad.eps,
                        "reflection": rad.reflection, "radiation_escaping": rad.escaping,
                        "two_sphere_max_relative_error": two_sphere_error(shading, references)})
            row.update(staleness_over_run(sets, args.warmup, args.steps))
            row["bed_row_abs_error"], row["bed_row_sum_error"] = bed_error(shading, bed)
            if rad.eps < 1.0 and rad.reflection == "iterative":
                row["iterative_vs_exact_max_error"], row["bounces"], row["exact_cg_iterations"] = reflection_error(sets)
        rows.append(row)
    json.dump({"scene": "jobs/scenes/radiation_shear.toml", "particles": last["baseline"].state.n_owned,
               "steps": args.steps, "reps": args.reps, "rays": RAYS, "variants": rows}, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
