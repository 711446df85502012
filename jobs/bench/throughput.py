#!/usr/bin/env python
"""Single-process DEM throughput on the peers' benchmark scene (../shared/peers/README.md).

N = 10,976 spheres d = 1, m = 1, phi = 0.55, k_n = 2e5, e = 0.9, k_t = 2/7 k_n,
eta_t = eta_n / 2, mu = 0.5, dt = 9.940e-5, shear rate 1 (Lees-Edwards), skin 0.1 d,
500 warm-up and 2,000 timed steps. Prints one JSON object.

    python jobs/bench/throughput.py --data /tmp/peers-run/prep.data
    python jobs/bench/throughput.py --data prep.data --lammps /path/to/lmp --deck in.shear.lammps --reps 3

With --lammps the LAMMPS deck runs in the same invocation, interleaved with pdem,
and the JSON gains the median ratio pdem / LAMMPS (the machines are noisy).

Heat: --thermal lumped|radial [--shells N] [--coupling-interval K] adds pdem's thermal model
(Pe = 1, Bi = 1, held regions); every repetition then also runs DEM alone, interleaved, and
the JSON gains the thermal overhead. With --lammps it runs the peers' `model granular_heat`
beside `model hooke`, so both heat costs stand side by side in one invocation.

    python jobs/bench/throughput.py --data prep.data --thermal radial --shells 10 --coupling-interval 1

--paired ROUNDS (with --thermal): the heat's cost measured within one simulation as well,
the noisy machine's drifts paired away: blocks of 30 steps alternate with the thermal
step due every step and never due (the coupling interval set to 1 and to 1e9: the same
state, lists and caches), in ABBA order; the JSON gains the median and quartiles of the
ratio of each block pair.
"""
import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time

SCENE = """
[particles]
{particles}
density = 1.909859317102744      # 6/pi: m = 1 for d = 1

[box]
boundary = "lees_edwards"
{box}

[shear]
rate = 1.0
initial_profile = true

[contact]
stiffness = 2.0e5
restitution = 0.9
friction = 0.5
tangential_stiffness_ratio = 0.2857142857142857
tangential_damping_ratio = 0.5

[integration]
time_step = 9.940173660e-05
neighbour_skin = 0.1

[output]
series_interval = 1000000
"""


THERMAL = """
[thermal]
model = "{model}"
shells = {shells}
peclet = 1.0
biot = 1.0
conductivity = 1.0
top_temperature = 400.0
bottom_temperature = 300.0
fixed_region_thickness = 1.5
"""


def scene_text(data, n, model="none", shells=10, interval=None, phi=0.55):
    """The peers' scene as TOML: from their data file, or a random packing of n at the same
    phi and box edge; with model lumped/radial the thermal section of the heat benchmarks."""
    if data:
        text = SCENE.format(particles=f'arrangement = "file"\nfile = {json.dumps(os.path.abspath(data))}', box="")
    else:
        edge = (n * 3.141592653589793 / 6 / phi) ** (1 / 3)
        text = SCENE.format(particles=f"count = {n}\ndiameter = 1.0\nseed = 8723911",
                            box=f"size = [{edge!r}, {edge!r}, {edge!r}]")
    if model != "none":
        text += THERMAL.format(model=model, shells=shells)
        if interval:
            text += f"coupling_interval = {interval}\n"
    return text


def make_scene(data, n, phi, thermal="none", shells=10, interval=None):
    from pdem.scene import load_scene
    return load_scene(text=scene_text(data, n, thermal, shells, interval, phi))


def run_pdem(scene, warmup, steps):
    from decomposition import SerialDomain
    from pdem.simulation import Simulation
    t0 = time.perf_counter()
    sim = Simulation(scene, SerialDomain())
    sim.step()                      # compiles (or loads from cache) every kernel
    compile_s = time.perf_counter() - t0
    sim.run(warmup - 1)
    builds0 = sim.nlist.builds
    for key in sim.timers:
        sim.timers[key] = 0.0
    t1 = time.perf_counter()
    sim.run(steps)
    wall = time.perf_counter() - t1
    n = len(sim.state)
    return {
        "particle_steps_per_second": n * steps / wall,
        "wall_seconds": wall,
        "seconds_per_phase": {k: round(v, 4) for k, v in sim.timers.items()},
        "other_seconds": round(wall - sum(sim.timers.values()), 4),
        "setup_and_compile_seconds": round(compile_s, 3),
        "neighbour_builds": sim.nlist.builds - builds0,
        "contacts_per_particle": 2 * sim.contacts.n_contacts / n,
    }


def run_paired(scene, warmup, rounds, block=30):
    """The thermal overhead from blocks of steps with and without thermal steps, alternating
    in one simulation (see --paired): median and quartiles of the per-pair ratio - 1."""
    from decomposition import SerialDomain
    from pdem.simulation import Simulation
    sim = Simulation(scene, SerialDomain())
    sim.run(warmup)
    thermal = sim.thermal
    every = thermal.interval
    with_heat, without = [], []
    for rep in range(rounds):
        for heat in ((False, True) if rep % 2 else (True, False)):
            thermal.interval = every if heat else 10 ** 9
            sim.run(2)                           # the switch's first steps are not timed
            t = time.perf_counter()
            sim.run(block)
            (with_heat if heat else without).append(time.perf_counter() - t)
    thermal.interval = every
    ratios = sorted(a / b - 1.0 for a, b in zip(with_heat, without))
    return {"rounds": rounds, "steps_per_block": block, "overhead_median": statistics.median(ratios),
            "overhead_quartiles": [ratios[len(ratios) // 4], ratios[3 * len(ratios) // 4]],
            "dem_step_seconds_median": statistics.median(without) / block}


def run_lammps(lmp, deck, data, workdir, model="hooke"):
    log = os.path.join(workdir, "log.bench")
    subprocess.run([lmp, "-in", deck, "-var", "model", model, "-var", "data", os.path.abspath(data),
                    "-log", log, "-screen", "none"], check=True, cwd=workdir,
                   env={**os.environ, "OMP_NUM_THREADS": "1"})
    loops = re.findall(r"Loop time of ([0-9.eE+-]+) on \d+ procs for (\d+) steps with (\d+) atoms", open(log).read())
    seconds, steps, atoms = loops[-1]
    return int(atoms) * int(steps) / float(seconds)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", help="start state: the peers' prep.data (LAMMPS data file)")
    parser.add_argument("--n", type=int, default=10976, help="particles when no --data is given")
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--reps", type=int, default=1, help="repetitions (median reported)")
    parser.add_argument("--lammps", help="LAMMPS binary to run side by side")
    parser.add_argument("--deck", help="LAMMPS deck (in.shear.lammps of the peers)")
    parser.add_argument("--thermal", choices=("none", "lumped", "radial"), default="none",
                        help="add pdem's thermal model (and run DEM alone beside it)")
    parser.add_argument("--shells", type=int, default=10, help="--thermal radial: shells")
    parser.add_argument("--coupling-interval", type=int, help="DEM steps per thermal step (default: derived)")
    parser.add_argument("--paired", type=int, default=0, metavar="ROUNDS",
                        help="--thermal: also the overhead from alternating blocks in one simulation")
    args = parser.parse_args()
    if args.lammps and not (args.deck and args.data):
        parser.error("--lammps needs --deck and --data")
    scene = make_scene(args.data, args.n, 0.55, args.thermal, args.shells, args.coupling_interval)
    dem = make_scene(args.data, args.n, 0.55) if args.thermal != "none" else None
    runs, lammps, dem_runs, lammps_heat = [], [], [], []
    with tempfile.TemporaryDirectory() as workdir:
        for _ in range(args.reps):
            runs.append(run_pdem(scene, args.warmup, args.steps))
            if dem is not None:
                dem_runs.append(run_pdem(dem, args.warmup, args.steps))
            if args.lammps:
                lammps.append(run_lammps(args.lammps, os.path.abspath(args.deck), args.data, workdir))
                if dem is not None:
                    lammps_heat.append(run_lammps(args.lammps, os.path.abspath(args.deck), args.data, workdir,
                                                  model="granular_heat"))
    best = sorted(runs, key=lambda r: r["particle_steps_per_second"])[len(runs) // 2]
    out = {
        "scene": "peers shear benchmark (Lees-Edwards, phi 0.55, hooke + history)",
        "start_state": args.data or "random packing made by pdem",
        "n_particles": scene.derived.n_particles,
        "steps": args.steps,
        "warmup_steps": args.warmup,
        "reps": args.reps,
        **best,
        "particle_steps_per_second_all": [round(r["particle_steps_per_second"]) for r in runs],
    }
    if dem_runs:
        out["thermal"] = {"model": args.thermal, "shells": args.shells if args.thermal == "radial" else 1,
                          "coupling_interval": scene.derived.thermal.interval,
                          "dem_alone_particle_steps_per_second": statistics.median(
                              r["particle_steps_per_second"] for r in dem_runs),
                          "overhead_vs_dem": statistics.median(
                              d["particle_steps_per_second"] / r["particle_steps_per_second"] - 1.0
                              for r, d in zip(runs, dem_runs))}
    if args.paired and args.thermal != "none":
        out.setdefault("thermal", {})["paired"] = run_paired(scene, args.warmup, args.paired)
    if lammps_heat:
        out["lammps_heat_overhead_vs_hooke"] = statistics.median(v / h - 1.0 for v, h in zip(lammps, lammps_heat))
        out["lammps_granular_heat_particle_steps_per_second"] = statistics.median(lammps_heat)
        out["heat_ratio_to_lammps_granular_heat"] = statistics.median(     # heat against heat
            r["particle_steps_per_second"] / h for r, h in zip(runs, lammps_heat))
    if lammps:
        out["lammps_particle_steps_per_second_all"] = [round(v) for v in lammps]
        out["lammps_particle_steps_per_second"] = statistics.median(lammps)
        out["ratio_to_lammps"] = statistics.median(
            r["particle_steps_per_second"] / v for r, v in zip(runs, lammps))
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
