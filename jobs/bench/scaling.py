#!/usr/bin/env python
"""Strong and weak scaling of the sheared box (the peers' contact law, phi = 0.55,
Lees-Edwards, slabs along z), printed as one JSON object.

    python jobs/bench/scaling.py --n 50000 --ranks 1,2
    python jobs/bench/scaling.py --n 50000 --ranks 1,2,4,8,16 --weak     # a 16-core machine
    python jobs/bench/scaling.py --ranks 1,2 --data prep.data --lammps LMP --deck in.shear.lammps
    python jobs/bench/scaling.py --n 50000 --ranks 1,2 --lammps LMP --deck in.shear.lammps   # the same 50k state
    python jobs/bench/scaling.py --n 50000 --ranks 1,2 --balance-interval 200   # slabs by measured time

`runs` (strong scaling, fixed N) has per rank count: ranks, n_particles,
particle_steps_per_second, speedup, capacity_particle_steps_per_second,
efficiency_vs_capacity, comm_fraction, ghost_fraction, bytes_sent_per_step_per_rank,
seconds_per_phase, loss_by_phase (the k-rank run's seconds per phase less the
concurrent one-rank runs', as shares of its wall time, with the untimed rest: they and the
efficiency sum to 1) and step_sync_bound (the ranks' own compute seconds over the sum of
each step's slowest rank: what a run that synchronises every step could reach were
communication free; below 1 when the cores' speed varies from step to step), and
ghost_exchange_seconds_per_step and reduction_seconds_per_step (a step's ghost update and
its reduction timed with the ranks in step after the run: what the step pays for them
before any wait). The capacity of K cores is measured in the same invocation:
K concurrent one-rank runs of N/K particles each (on shared vCPUs two processes do
not get twice the throughput of one), their timed steps started together, as all their
particle-steps over the span until the last one ends (what K cores do together; the
sum of each run's own rate, `capacity_sum_of_rates`, also counts the end of a run that
finished early, which ran alone and faster). Each rank count's run and its capacity
alternate --repeat times (default 3): the row is the repetition of median efficiency,
its rate and efficiency the medians, and `repeats` holds every figure's median, min,
max and values (on shared vCPUs one pair of runs varies by +-15 %). `weak_runs` keeps
N/K fixed, stretching z.

With --lammps the peers' LAMMPS deck (`gran/hooke/history`, its own skin and 3-D
decomposition) runs the same state (the packing written as a LAMMPS data file, or the
--data file) on the same rank counts, and its capacity as K concurrent one-process runs
of the N/K packing, alternating with pdem's: `lammps` has the same rows, so both
codes' efficiency against their own capacity stand side by side (what the machine
allows a per-step-synchronised code).
"""
import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def mpiexec():
    """The launcher: PDEM_MPIEXEC (e.g. "srun --mpi=pmix") or the mpiexec beside python."""
    if os.environ.get("PDEM_MPIEXEC"):
        return os.environ["PDEM_MPIEXEC"]
    found = shutil.which("mpiexec", path=os.path.dirname(sys.executable) + os.pathsep + os.environ.get("PATH", ""))
    if not found:
        sys.exit("scaling.py: no mpiexec; pip install mpich (or load your MPI)")
    return found


def write_state(path, n, tiles=1):
    """A random packing of n particles (phi 0.55), tiled `tiles` times along z."""
    from pdem.box import Box
    from pdem.simulation import initial_state
    from scaling_run import make_scene
    scene = make_scene(n, 1.0, None)
    d = scene.derived
    state = initial_state(scene, Box(d.box, "lees_edwards", d.shear_rate))
    import h5py
    with h5py.File(path, "w") as f:
        cols = {k: [] for k in ("x", "y", "z", "vx", "vy", "vz", "radius")}
        for t in range(tiles):
            x = state.x.copy()
            x[:, 2] += t * d.box[2]
            for k, c in zip("xyz", range(3)):
                cols[k].append(x[:, c])
                cols["v" + k].append(state.v[:, c])
            cols["radius"].append(state.radius)
        for k, v in cols.items():
            f[k] = np.concatenate(v)
    return d.box


def write_lammps_data(path, h5_path, box):
    """The same start state as a LAMMPS data file (atom_style sphere, density 6/pi as
    the peers' deck: m = 1 for d = 1), for LAMMPS runs of the very state pdem runs."""
    import h5py
    with h5py.File(h5_path, "r") as f:
        x = np.stack([f[k][:] for k in "xyz"], axis=1)
        v = np.stack([f["v" + k][:] for k in "xyz"], axis=1)
        d = 2.0 * f["radius"][:]
    n = len(d)
    ids = np.arange(1, n + 1)
    with open(path, "w") as out:
        out.write(f"pdem start state for LAMMPS\n\n{n} atoms\n1 atom types\n\n")
        for name, length in zip("xyz", box):
            out.write(f"0 {length!r} {name}lo {name}hi\n")
        out.write("\nAtoms # sphere\n\n")
        np.savetxt(out, np.column_stack([ids, np.ones(n), d, np.full(n, 6.0 / np.pi), x]),
                   fmt=["%d", "%d", "%.17g", "%.17g", "%.17g", "%.17g", "%.17g"])
        out.write("\nVelocities\n\n")
        np.savetxt(out, np.column_stack([ids, v, np.zeros((n, 3))]), fmt=["%d"] + ["%.17g"] * 6)


def pdem_worker(ranks, data, box, args, concurrent=1, together=None):
    """Throughput of `concurrent` simultaneous runs (one JSON row each); `together`: a
    fresh directory through which they start their timed steps at once."""
    command = [sys.executable, os.path.join(HERE, "scaling_run.py"), "--data", data,
               "--steps", str(args.steps), "--warmup", str(args.warmup)]
    if together:
        command += ["--start-with", together, str(concurrent)]
    if args.balance_interval:
        command += ["--balance-interval", str(args.balance_interval), "--balance-weight", args.balance_weight]
    if args.ghost_transport != "auto":
        command += ["--ghost-transport", args.ghost_transport]
    if ranks > 1:
        command = mpiexec().split() + ["-n", str(ranks)] + command
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if not data.endswith(".data"):
        command += ["--box", ",".join(repr(float(v)) for v in box)]
    procs = [subprocess.Popen(command, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(concurrent)]
    rows = []
    for p in procs:
        out, err = p.communicate()
        if p.returncode:
            sys.exit(f"scaling.py: worker failed:\n{err[-2000:]}")
        rows.append(json.loads(out.strip().splitlines()[-1]))
    return rows


def lammps_run(lmp, lmp_mpiexec, deck, data, ranks, workdir, args, concurrent=1):
    """Particle-steps per second of the peers' deck on `ranks` processes, or with
    `concurrent` simultaneous one-process runs the sum of their rates (LAMMPS' capacity;
    they start together, but unlike pdem's no mark aligns their timed loops)."""
    procs = []
    for c in range(concurrent):
        log = os.path.join(workdir, f"log.lammps{ranks}.{c}")
        command = [lmp, "-in", deck, "-var", "model", "hooke", "-var", "data", os.path.abspath(data),
                   "-var", "nrun", str(args.steps), "-var", "nwarm", str(args.warmup), "-log", log, "-screen", "none"]
        if ranks > 1:
            command = lmp_mpiexec.split() + ["-n", str(ranks)] + command
        procs.append((log, subprocess.Popen(command, cwd=workdir, env={**os.environ, "OMP_NUM_THREADS": "1"})))
    rate = 0.0
    for log, p in procs:
        if p.wait():
            sys.exit(f"scaling.py: LAMMPS failed, see {log}")
        seconds, steps, atoms = re.findall(r"Loop time of ([0-9.eE+-]+) on \d+ procs for (\d+) steps with (\d+) atoms",
                                           open(log).read())[-1]
        rate += int(atoms) * int(steps) / float(seconds)
    return rate


def loss_by_phase(row, parts):
    """Where the k-rank run lost against its capacity, as shares of its wall time: each
    timed phase's seconds (the ranks' mean) less the concurrent one-rank runs' (their
    mean: each did what one rank does), `untimed` the same for the wall time outside the
    phases, and `capacity_end_spread` (negative) what the capacity's span gained from its
    runs not ending together. efficiency_vs_capacity and the shares sum to 1."""
    wall = row["wall_seconds"]
    phases = row["seconds_per_phase"]
    theirs = {k: float(np.mean([p["seconds_per_phase"][k] for p in parts])) for k in phases}
    their_wall = float(np.mean([p["wall_seconds"] for p in parts]))
    span = max(p["wall_seconds"] for p in parts)
    scale = row["n_particles"] / sum(p["n_particles"] for p in parts)    # k (N // k) may fall short of N
    shares = {k: (phases[k] - theirs[k]) / wall for k in phases if phases[k] or theirs[k]}
    shares["capacity_end_spread"] = (their_wall - span) / wall
    # the rest of the loss, (wall - span) / wall: the time outside the phases, theirs
    # subtracted (and the shortfall of k (N // k) particles, if any)
    shares["untimed"] = (wall - scale * span) / wall - sum(shares.values())
    return shares


def summarise(reps):
    """One row for the repetitions of a rank count: the repetition of median efficiency
    (or rate) with every field it measured, the median rate, and each figure's spread."""
    key = "efficiency_vs_capacity" if reps[0].get("efficiency_vs_capacity") is not None else "particle_steps_per_second"
    row = dict(sorted(reps, key=lambda r: r[key])[len(reps) // 2])
    for name in ("particle_steps_per_second", "efficiency_vs_capacity", "step_sync_bound"):
        if all(r.get(name) is not None for r in reps):
            row[name] = float(np.median([r[name] for r in reps]))
    row["repeats"] = {name: spread([r[name] for r in reps]) for name in
                      ("particle_steps_per_second", "capacity_particle_steps_per_second", "efficiency_vs_capacity",
                       "step_sync_bound", "ghost_exchange_seconds_per_step") if all(r.get(name) is not None for r in reps)}
    return row


def spread(values):
    """median, lowest and highest of the repetitions"""
    return {"median": float(np.median(values)), "min": float(np.min(values)), "max": float(np.max(values)),
            "each": [float(v) for v in values]}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=50000, help="particles (strong scaling)")
    parser.add_argument("--ranks", default="1,2", help="comma-separated rank counts")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--weak", action="store_true", help="also weak scaling, n / max(ranks) particles per rank")
    parser.add_argument("--repeat", type=int, default=3,
                        help="alternations of each rank count's run with its capacity (and LAMMPS'); medians reported")
    parser.add_argument("--no-capacity", action="store_true", help="skip the concurrent one-rank runs")
    parser.add_argument("--data", help="start state (e.g. the peers' prep.data) instead of a packing")
    parser.add_argument("--balance-interval", type=int, default=0,
                        help="decomposition.balance_interval of the runs (0: fixed equal slabs)")
    parser.add_argument("--balance-weight", default="time", help="decomposition.balance_weight (count, pairs, time)")
    parser.add_argument("--ghost-transport", default="auto", choices=("auto", "messages"),
                        help="decomposition.ghost_transport of the runs (auto: a shared window between ranks of a node)")
    parser.add_argument("--lammps", help="LAMMPS binary: run the peers' deck on the same rank counts")
    parser.add_argument("--lammps-mpiexec", help="mpiexec matching the LAMMPS build (default: ours)")
    parser.add_argument("--deck", help="the peers' in.shear.lammps")
    args = parser.parse_args()
    ranks = [int(k) for k in args.ranks.split(",")]
    out = {"benchmark": "sheared box, peers' contact law, phi 0.55, Lees-Edwards, slabs along z",
           "cores": os.cpu_count(), "steps": args.steps, "warmup_steps": args.warmup}
    with tempfile.TemporaryDirectory() as work:
        if args.data:
            from scaling_run import make_scene
            data, box = args.data, make_scene(0, 1.0, args.data).derived.box
            n = make_scene(0, 1.0, args.data).derived.n_particles
        else:
            n = args.n
            data = os.path.join(work, f"state{n}.h5")
            box = write_state(data, n)
        lammps = None
        if args.lammps:
            if args.data and not args.data.endswith(".data"):
                sys.exit("scaling.py: --lammps runs a LAMMPS data file (--data prep.data) or the built-in packing")
            lammps_data = os.path.abspath(args.data) if args.data else os.path.join(work, f"state{n}.data")
            if not args.data:
                write_lammps_data(lammps_data, data, box)
            lammps = (args.lammps, args.lammps_mpiexec or mpiexec(), os.path.abspath(args.deck))
        runs, peers = [], []
        for k in ranks:
            capacity_state = None
            if k > 1 and not args.no_capacity:
                part = os.path.join(work, f"state{n // k}.h5")
                capacity_state = (part, write_state(part, n // k))
                if lammps:
                    write_lammps_data(os.path.join(work, f"state{n // k}.data"), part, capacity_state[1])
            reps, peer_reps = [], []
            # the k-rank run and the capacity alternate, `repeat` times: the machine's load
            # drifts within minutes, so each efficiency pairs runs made one after the other
            for _ in range(args.repeat):
                row = pdem_worker(k, data, box, args)[0]
                if k == 1:
                    capacity = row["particle_steps_per_second"]
                elif capacity_state:
                    together = tempfile.mkdtemp(dir=work)
                    parts = pdem_worker(1, *capacity_state, args, concurrent=k, together=together)
                    # what the k cores do together: all the particle-steps over the span until
                    # the last run ends (their timed steps start at once); the sum of each run's
                    # own rate counted the end of a run that finished early and ran alone
                    capacity = (sum(r["n_particles"] * r["steps"] for r in parts)
                                / max(r["wall_seconds"] for r in parts))
                    row["capacity_sum_of_rates"] = sum(r["particle_steps_per_second"] for r in parts)
                    row["loss_by_phase"] = loss_by_phase(row, parts)
                else:
                    capacity = None
                row["capacity_particle_steps_per_second"] = capacity
                row["efficiency_vs_capacity"] = row["particle_steps_per_second"] / capacity if capacity else None
                reps.append(row)
                if lammps:
                    rate = lammps_run(*lammps, lammps_data, k, work, args)
                    if k == 1:
                        peer_capacity = rate
                    elif capacity_state:
                        peer_capacity = lammps_run(*lammps, os.path.join(work, f"state{n // k}.data"), 1, work, args,
                                                   concurrent=k)
                    else:
                        peer_capacity = None
                    peer_reps.append({"ranks": k, "particle_steps_per_second": rate,
                                      "capacity_particle_steps_per_second": peer_capacity,
                                      "efficiency_vs_capacity": rate / peer_capacity if peer_capacity else None})
            runs.append(summarise(reps))
            if lammps:
                peers.append(summarise(peer_reps))
        base = runs[0]["particle_steps_per_second"] if ranks[0] == 1 else None
        for row in runs:
            row["speedup"] = row["particle_steps_per_second"] / base if base else None
        out["runs"] = runs
        if args.weak:
            per_rank = n // max(ranks)
            tile = os.path.join(work, f"tile{per_rank}.h5")
            weak = []
            for k in ranks:
                tile_box = write_state(tile, per_rank, tiles=k)
                tile_box = [tile_box[0], tile_box[1], tile_box[2] * k]
                weak.append(pdem_worker(k, tile, tile_box, args)[0])
            for row in weak:
                row["efficiency"] = (row["particle_steps_per_second"] / row["ranks"]) / weak[0]["particle_steps_per_second"]
            out["weak_runs"] = weak
        if lammps:
            out["lammps"] = peers
            for row, peer in zip(runs, peers):
                row["ratio_to_lammps"] = row["particle_steps_per_second"] / peer["particle_steps_per_second"]
            base = peers[0]["particle_steps_per_second"] if ranks[0] == 1 else None
            for peer in peers:
                peer["speedup"] = peer["particle_steps_per_second"] / base if base else None
    json.dump(out, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
