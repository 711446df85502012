#!/usr/bin/env python
"""One timed run of the sheared box on however many ranks mpiexec gave it; the root
prints one JSON line. Driven by scaling.py; also usable alone:

    mpiexec -n 4 python jobs/bench/scaling_run.py --n 50000 --steps 1000
"""
import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from throughput import SCENE  # noqa: E402  the peers' contact parameters


def make_scene(n, stretch, data, box=None, balance_interval=0, balance_weight="count", ghost_transport="auto"):
    from pdem.scene import load_scene
    if data:
        size = f"size = [{box}]" if box else ""      # LAMMPS data files carry their box
        text = SCENE.format(particles=f'arrangement = "file"\nfile = {json.dumps(os.path.abspath(data))}', box=size)
    else:
        edge = (n / stretch * 3.141592653589793 / 6 / 0.55) ** (1 / 3)   # phi = 0.55
        text = SCENE.format(particles=f"count = {n}\ndiameter = 1.0\nseed = 8723911",
                            box=f"size = [{edge!r}, {edge!r}, {edge * stretch!r}]")
    text += f'\n[decomposition]\nghost_transport = "{ghost_transport}"\n'
    if balance_interval:
        text += f'balance_interval = {balance_interval}\nbalance_weight = "{balance_weight}"\n'
    return load_scene(text=text)


def start_together(directory, count, timeout=600.0):
    """Wait until `count` runs have written their mark in `directory`: concurrent runs
    that measure what the cores give together must run their timed steps together (one
    that starts its window early, or ends it early, runs part of it alone and faster)."""
    open(os.path.join(directory, f"ready.{os.getpid()}"), "w").close()
    deadline = time.monotonic() + timeout
    while sum(name.startswith("ready.") for name in os.listdir(directory)) < int(count):
        if time.monotonic() > deadline:
            sys.exit("scaling_run.py: the other concurrent runs never got ready")
        time.sleep(0.002)


def exchange_cost(domain, state, rounds=300):
    """What a step's ghost update and its reduction cost with the ranks in step, after
    the run: (median of begin, the step's reduction, finish less the reduction alone;
    the reduction alone), seconds. The update's messages travel inside the MPI call that
    follows their start (MPICH has no progress thread), so the step's reduction is
    where a step pays for them, whatever compute lies between."""
    one = [0.0] * 6
    loop, alone = [], []
    for _ in range(rounds):
        domain.comm.Barrier()
        t = time.perf_counter()
        domain.max(one)
        alone.append(time.perf_counter() - t)
        domain.comm.Barrier()
        t = time.perf_counter()
        domain.begin_ghost_update(state)
        domain.max(one)
        domain.finish_ghost_update(state)
        loop.append(time.perf_counter() - t)
    reduction = domain.max(float(np.median(alone)))
    return domain.max(float(np.median(loop))) - reduction, reduction


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=50000)
    parser.add_argument("--stretch", type=float, default=1.0, help="Lz / Lx (weak scaling stretches z)")
    parser.add_argument("--data", help="start state file instead of a packing")
    parser.add_argument("--box", help="Lx,Ly,Lz of a --data file that has no box")
    parser.add_argument("--warmup", type=int, default=200)
    parser.add_argument("--balance-interval", type=int, default=0)
    parser.add_argument("--balance-weight", default="count")
    parser.add_argument("--ghost-transport", default="auto")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--start-with", nargs=2, metavar=("DIR", "K"),
                        help="start timing only once K runs given the same DIR are warm (scaling.py's capacity)")
    args = parser.parse_args()

    from decomposition import make_domain
    from pdem.simulation import Simulation
    scene = make_scene(args.n, args.stretch, args.data, args.box, args.balance_interval, args.balance_weight,
                       args.ghost_transport)
    domain = make_domain(scene)
    sim = Simulation(scene, domain)
    sim.run(args.warmup)
    for key in sim.timers:
        sim.timers[key] = 0.0
    bytes0 = domain.bytes_sent
    builds0 = sim.nlist.builds
    # each step's compute seconds (waits excluded), to see what the per-step
    # synchronisation costs when the ranks' cores are unevenly fast from step to step
    work = []
    step = sim.step

    def timed_step(*a, **k):
        before = sum(sim.timers[p] for p in sim.COMPUTE_PHASES)
        step(*a, **k)
        work.append(sum(sim.timers[p] for p in sim.COMPUTE_PHASES) - before)

    sim.step = timed_step
    if args.start_with:
        start_together(*args.start_with)
    if domain.size > 1:
        domain.comm.Barrier()
    t0 = time.perf_counter()
    sim.run(args.steps)
    if domain.size > 1:
        domain.comm.Barrier()
    wall = time.perf_counter() - t0
    phases = {k: domain.sum(v) / domain.size for k, v in sim.timers.items()}
    phases_max = {k: domain.max(v) for k, v in sim.timers.items()}
    owned = domain.sum(float(sim.state.n_owned))
    ghosts = domain.sum(float(len(sim.state.radius) - sim.state.n_owned))
    sent = domain.sum(float(domain.bytes_sent - bytes0))
    work = np.asarray(work)
    slowest = np.asarray(domain.max(work.tolist())) if domain.size > 1 else work
    # own compute over the sum of each step's slowest rank: the efficiency a run that
    # synchronises every step could reach with free communication
    sync_bound = domain.sum(float(work.sum())) / domain.size / max(float(slowest.sum()), 1e-300)
    exchange, reduction = exchange_cost(domain, sim.state) if domain.size > 1 else (0.0, 0.0)
    if domain.is_root:
        print(json.dumps({
            "ranks": domain.size,
            "n_particles": sim.n_global,
            "steps": args.steps,
            "wall_seconds": wall,
            "particle_steps_per_second": sim.n_global * args.steps / wall,
            "seconds_per_phase": phases,
            "seconds_per_phase_max": phases_max,
            "comm_fraction": phases["communicate"] / wall,
            "ghost_fraction": ghosts / owned,
            "bytes_sent_per_step_per_rank": sent / args.steps / domain.size,
            "neighbour_builds": sim.nlist.builds - builds0,
            "step_sync_bound": sync_bound,
            "ghost_exchange_seconds_per_step": exchange,
            "reduction_seconds_per_step": reduction,
        }), flush=True)


if __name__ == "__main__":
    main()
