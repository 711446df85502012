#!/usr/bin/env python
"""The speed/accuracy trade of every accuracy knob, measured, as one JSON object.

For each knob, at least four values, each run against a converged reference of the same
scene, with the cost relative to the knob's default, measured in the same invocation:

- a sheared bed with heat and radiation (Lees-Edwards, phi 0.58, gdot* 1e-2, Pe 1, Bi 1,
  T_top 1000 K / T_bot 500 K, black or grey spheres): steady-state means (MSER-5 window
  of the reference, batch-means errors) of q_cond_y, q_conv_y, q_trans, q_rad_y,
  mean_temperature, pressure, shear_stress. error = |x - x_ref| / |x_ref|, error_stat =
  the two standard errors combined, relative; a difference below error_stat is noise.
  Knobs that do not touch the motion (thermal, radiation) keep the DEM trajectory bit for
  bit, so their differences are systematic even where error_stat is larger.
- the analytic cases: the cooling sphere (Appendix C) against the series, over Bi, for
  thermal.model = lumped and thermal.shells (largest error of the surface and of the
  volume-mean temperature, relative to T0 - T_f, over Fo 0.02 ... 1) and the two-sphere and
  bed view factors against ray tracing for radiation.surface_points.

Rows: {"knob", "value", "quantity", "error", "error_stat", "relative_cost"}. Also writes
tradeoff.csv, tradeoff.png (error against cost, the Pareto front per knob) and
pdem/advice_table.json (what `pdem advise` reads) beside them.

    python jobs/bench/tradeoff.py --quick          # <= 10 minutes on two cores
    python jobs/bench/tradeoff.py                  # larger bed, longer runs
"""
import argparse
import csv
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.join(ROOT, "tests"))

BED = """
[particles]
arrangement = "random"
diameter = 1.0e-3
density = 2500.0
volume_fraction = 0.58
seed = 11
[box]
boundary = "lees_edwards"
size_in_diameters = [{edge}, {edge}, {edge}]
[shear]
rate = 10.0
gdot_star = 1.0e-2
[contact]
restitution = 0.9
friction = 0.1
[integration]
steps = {steps}
[output]
series_interval = {interval}
snapshot_interval = 0
profile_bins = 8
[thermal]
model = "radial"
shells = 10
peclet = 1.0
biot = 1.0
conductivity = 1.0
top_temperature = 1000.0
bottom_temperature = 500.0
initial_profile = "linear"
fixed_region_thickness = 1.5e-3
[radiation]
model = "view_factor"
emissivity = 1.0
"""
QUANTITIES = ("q_cond_y", "q_conv_y", "q_trans", "q_rad_y", "mean_temperature", "pressure", "shear_stress")

# knob -> (default, reference, values); None: the scene's derived default
KNOBS = {
    "thermal.shells": (10, 40, [2, 3, 5, 10, 20]),
    "thermal.coupling_interval": (None, 1, [2, 8, 32, 128]),
    "integration.steps_per_contact": (64, 256, [16, 32, 64, 128]),
    "radiation.surface_points": (400, 1600, [50, 100, 200, 400]),
    "radiation.update_interval": (1, 1, [2, 4, 8, 16]),
    "radiation.view_factor_interval": (10, 1, [3, 10, 30, 100]),
    "radiation.cutoff": (3.0, 5.0, [1.5, 2.0, 3.0, 4.0]),
    "radiation.reflection_tolerance": (1e-3, None, [1e-1, 3e-2, 1e-2, 1e-3]),
    "radiation.radiosity_tolerance": (1e-10, 1e-12, [1e-2, 1e-4, 1e-6, 1e-8]),
}
# grey spheres for the reflection knobs (black ones do not reflect)
GREY = ["radiation.emissivity=0.5"]


BED_STEPS = [8200]


def bed_text(quick):
    edge, steps = (9, 8200) if quick else (12, 20400)      # a strain of 2 (quick) or 5
    BED_STEPS[0] = steps
    return BED.format(edge=edge, steps=steps, interval=steps // 200)


def run_bed(text, sets):
    """(averages over the second half, wall seconds of the stepping) of one bed run."""
    from pdem.api import Simulation, load_scene
    from pdem.results import steady_averages
    scene = load_scene(text, overrides=sets)
    sim = Simulation(scene)
    t0 = time.perf_counter()
    sim.run(scene.integration.steps)
    wall = time.perf_counter() - t0
    series = sim.series
    start = len(series["step"]) // 2       # the same window for every run: the second half
    averages = steady_averages(series, list(QUANTITIES), start_index=start)
    return {k: (a.mean, a.error) for k, a in averages.items()}, wall


def _job(args):
    text, sets = args
    try:
        return run_bed(text, sets)
    except Exception as err:           # a knob value the scene refuses (e.g. the coupling limit)
        return str(err).splitlines()[0], math.nan


def knob_sets(knob, value):
    """The overrides of one knob value; the reflection tolerance's reference (None) is the
    exact radiosity solved to 1e-12."""
    base = GREY if knob in ("radiation.reflection_tolerance", "radiation.radiosity_tolerance") else []
    if knob == "integration.steps_per_contact":       # the same simulated time: steps follow dt
        steps = int(round(BED_STEPS[0] * value / 64))
        base = [f"integration.steps={steps}", f"output.series_interval={max(1, steps // 200)}"]
    if knob == "radiation.surface_points":             # the points' knob: their shadowing
        base = ["radiation.shadowing='points'"]
    if knob == "radiation.reflection_tolerance":
        if value is None:
            return base + ["radiation.radiosity_tolerance=1e-12"]
        base = base + ["radiation.reflection='iterative'"]
    return base + [f"{knob}={value!r}"]


def bed_rows(quick, jobs):
    text = bed_text(quick)
    plan = []          # (knob, value, role)
    for knob, (default, reference, values) in KNOBS.items():
        chosen = list(values)
        if default is not None and default not in chosen:
            chosen.append(default)
        plan.append((knob, reference, "reference"))
        plan += [(knob, v, "value") for v in chosen if v != reference]
        if default is None:
            plan.append((knob, None, "default"))
    tasks = [(text, [] if role == "default" else knob_sets(k, v)) for k, v, role in plan]
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        results = list(pool.map(_job, tasks))
    by_knob = {}
    for (knob, value, role), result in zip(plan, results):
        by_knob.setdefault(knob, []).append((value, role, result))
    rows = []
    for knob, entries in by_knob.items():
        ref = next(r for v, role, r in entries if role == "reference")
        default_value = KNOBS[knob][0]
        default_entry = next((r for v, role, r in entries if (v == default_value and default_value is not None)
                              or role == "default"), ref)
        cost0 = default_entry[1]
        for value, role, (avg, wall) in entries:
            if role == "reference":
                continue
            label = value if value is not None else "default"
            if isinstance(avg, str):
                rows.append({"knob": knob, "value": label, "quantity": "refused", "error": math.nan,
                             "error_stat": math.nan, "relative_cost": math.nan, "message": avg})
                continue
            for q in QUANTITIES:
                if q not in avg or q not in ref[0] or ref[0][q][0] == 0:
                    continue
                x, e = avg[q]
                xr, er = ref[0][q]
                rows.append({"knob": knob, "value": label, "quantity": q, "error": abs(x - xr) / abs(xr),
                             "error_stat": math.hypot(e, er) / abs(xr), "relative_cost": wall / cost0})
    return rows


def cooling_sphere_rows(bis=(0.01, 0.1, 0.5, 1.0, 2.0, 5.0, 10.0, 50.0), shells=(2, 3, 5, 10, 20, 40)):
    """Largest error of the surface and volume-mean temperature (relative to T0 - T_f) over
    Fo 0.02 ... 1 against the series solution, for lumped and radial shells at each Bi
    (diameter based); the time step is Fo 1e-3, so time errors stay below 1e-3."""
    from thermal_cost import sphere_theta
    from pdem.api import Simulation, load_scene
    path = os.path.join(ROOT, "jobs", "scenes", "cooling_sphere.toml")
    R, lam, rho_c = 5e-3, 1.0, 1000 * 300.0
    t_cond = rho_c * R * R / lam
    rows = []
    fos = (0.02, 0.05, 0.1, 0.2, 0.4, 0.7, 1.0)
    for bi in bis:
        alpha = bi * lam / (2 * R)
        dt = 1e-3 * t_cond
        variants = [("lumped", 1)] + [("radial", n) for n in shells]
        for model, n in variants:
            sets = {"thermal.model": model, "thermal.heat_transfer_coefficient": alpha, "integration.time_step": dt,
                    "integration.steps": int(round(1.0 * t_cond / dt))}
            if model == "radial":
                sets["thermal.shells"] = n
            sim = Simulation(load_scene(path, overrides=sets))
            engine = sim.engine
            worst_surface = worst_mean = 0.0
            t0 = time.perf_counter()
            for fo in fos:
                sim.run(int(round(fo * t_cond / dt)) - sim.step)
                exact_shells, exact_mean = sphere_theta(np.array([1.0]), fo, bi / 2)
                fields = engine.thermal.snapshot_fields(engine)
                surface = (fields["T_surface"][0] - 300.0) / 500.0
                mean = (fields["T_vol"][0] - 300.0) / 500.0
                worst_surface = max(worst_surface, abs(surface - exact_shells[0]))
                worst_mean = max(worst_mean, abs(mean - exact_mean))
            wall = time.perf_counter() - t0
            knob = "thermal.model=lumped" if model == "lumped" else "thermal.shells"
            for q, e in (("cooling_sphere_T_surface", worst_surface), ("cooling_sphere_T_vol", worst_mean)):
                rows.append({"knob": knob, "value": n, "biot": bi, "quantity": q, "error": e, "error_stat": 0.0,
                             "relative_cost": wall})
    # cost relative to 10 shells at the same Bi
    for row in rows:
        ref = next(r for r in rows if r["knob"] == "thermal.shells" and r["value"] == 10 and r["biot"] == row["biot"]
                   and r["quantity"] == row["quantity"])
        row["relative_cost"] = row["relative_cost"] / ref["relative_cost"]
    return rows


def view_factor_rows(points=(50, 100, 200, 400, 1600)):
    from radiation_cost import bed_error, bed_reference, two_sphere_error
    from raytrace import ray_trace
    gaps = (0.0, 0.1, 0.5, 1.0, 2.0)
    references = {g: ray_trace([[0, 0, 0], [1.0 + 0.5 * g, 0, 0]], [0.5, 0.5], 0, 400_000)[1] for g in gaps}
    bed = bed_reference()
    rows = []
    timing = {}
    two_sphere_error({"shadowing": "points", "surface_points": points[0]}, references)   # compile first
    for n in points:
        t0 = time.perf_counter()
        shading = {"shadowing": "points", "surface_points": n}
        two = two_sphere_error(shading, references)
        abs_err, sum_err = bed_error(shading, bed)
        timing[n] = time.perf_counter() - t0
        rows.append({"knob": "radiation.surface_points", "value": n, "quantity": "view_factor_two_spheres",
                     "error": two, "error_stat": 0.0, "relative_cost": timing[n]})
        rows.append({"knob": "radiation.surface_points", "value": n, "quantity": "view_factor_bed_row",
                     "error": abs_err, "error_stat": 0.0, "relative_cost": timing[n]})
    for row in rows:
        row["relative_cost"] /= timing[400]
    return rows


def lumped_bed_rows(quick, jobs, bis=(0.1, 1.0, 10.0)):
    """The lumped model in the bed (no radiation) against 40 shells at the same Bi: what a
    uniform particle temperature does to the fluxes of a sheared bed."""
    text = bed_text(quick).split("[radiation]")[0]
    tasks = []
    for bi in bis:
        tasks.append((text, ["thermal.model='lumped'", f"thermal.biot={bi}"]))
        tasks.append((text, ["thermal.shells=40", f"thermal.biot={bi}"]))
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        results = list(pool.map(_job, tasks))
    rows = []
    for k, bi in enumerate(bis):
        (avg, wall), (ref, wall_ref) = results[2 * k], results[2 * k + 1]
        for q in QUANTITIES:
            if q in avg and q in ref and ref[q][0] != 0:
                rows.append({"knob": "thermal.model=lumped", "value": bi, "quantity": q,
                             "error": abs(avg[q][0] - ref[q][0]) / abs(ref[q][0]),
                             "error_stat": math.hypot(avg[q][1], ref[q][1]) / abs(ref[q][0]),
                             "relative_cost": wall / wall_ref})
    return rows


def model_rows(quick, jobs, reps=3):
    """Wall time of the bed with DEM alone, + lumped, + radial (10 shells), + radiation,
    interleaved `reps` times (median), relative to DEM alone."""
    full = bed_text(quick)
    dem = full.split("[thermal]")[0]
    no_rad = full.split("[radiation]")[0]
    variants = {"dem": (dem, []), "lumped": (no_rad, ["thermal.model='lumped'"]), "radial": (no_rad, []),
                "radial+radiation": (full, [])}
    walls = {name: [] for name in variants}
    for _ in range(reps):
        with ProcessPoolExecutor(max_workers=1) as pool:     # one at a time: timings side by side
            for name, (text, sets) in variants.items():
                walls[name].append(pool.submit(_job, (text, sets)).result()[1])
    base = float(np.median(walls["dem"]))
    return [{"knob": "models", "value": name, "quantity": "wall_time", "error": 0.0, "error_stat": 0.0,
             "relative_cost": float(np.median(w)) / base} for name, w in walls.items()]


def pareto_png(rows, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 5.5))
    for knob in dict.fromkeys(r["knob"] for r in rows):
        pts = [(r["relative_cost"], r["error"]) for r in rows if r["knob"] == knob and math.isfinite(r["error"])
               and math.isfinite(r["relative_cost"]) and r["error"] > 0]
        if not pts:
            continue
        # per value: the worst error over the reported quantities
        ax.scatter(*zip(*pts), s=12, label=knob)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("cost relative to the default")
    ax.set_ylabel("relative error against the converged reference")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def advice_table(rows, conductivity_path):
    """The measurements `pdem advise` reads (pdem/advice_table.json)."""
    sphere = [r for r in rows if r["quantity"].startswith("cooling_sphere")]
    bed = [r for r in rows if r["quantity"] in QUANTITIES]
    with open(conductivity_path) as fh:
        cond = json.load(fh)["rows"]
    return {
        "generated": time.strftime("%Y-%m-%d"),
        "cooling_sphere": sphere,
        "bed": bed,
        "view_factors": [r for r in rows if r["quantity"].startswith("view_factor")],
        "radiative_conductivity": cond,
        "models": [r for r in rows if r["knob"] == "models"],
    }


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a smaller bed and shorter runs (<= 10 min on 2 cores)")
    parser.add_argument("--jobs", type=int, default=2, help="bed runs at once")
    parser.add_argument("--out", default=HERE, help="folder for tradeoff.json/.csv/.png")
    parser.add_argument("--no-table", action="store_true", help="do not rewrite pdem/advice_table.json")
    args = parser.parse_args()
    t0 = time.perf_counter()
    rows = (cooling_sphere_rows() + view_factor_rows() + bed_rows(args.quick, args.jobs)
            + lumped_bed_rows(args.quick, args.jobs) + model_rows(args.quick, args.jobs, reps=1 if args.quick else 3))
    result = {"quick": args.quick, "bed": bed_text(args.quick).strip(), "seconds": time.perf_counter() - t0,
              "rows": rows}
    with open(os.path.join(args.out, "tradeoff.json"), "w") as fh:
        json.dump(result, fh, indent=1, default=str)
    with open(os.path.join(args.out, "tradeoff.csv"), "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["knob", "value", "biot", "quantity", "error", "error_stat",
                                                "relative_cost", "message"], restval="")
        writer.writeheader()
        writer.writerows(rows)
    pareto_png(rows, os.path.join(args.out, "tradeoff.png"))
    if not args.no_table:
        with open(os.path.join(ROOT, "pdem", "advice_table.json"), "w") as fh:
            json.dump(advice_table(rows, os.path.join(HERE, "radiative_conductivity.json")), fh, indent=1, default=str)
    print(json.dumps(result, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
