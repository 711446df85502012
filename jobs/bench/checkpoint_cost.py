#!/usr/bin/env python
"""What a checkpoint costs: size per particle, write and read (resume set-up) time
against the time of one DEM step of the same run, on the ranks it is started on.

    python jobs/bench/checkpoint_cost.py                 # 1e5 particles, one rank
    mpiexec -n 2 python jobs/bench/checkpoint_cost.py    # the same on two ranks
    python jobs/bench/checkpoint_cost.py --n 20000 --thermal radial

The scene is the peers' sheared box (throughput.py, thermal_cost.py) with N particles.

The write includes the neighbour rebuild a checkpoint forces; the read is
`Checkpoint(path)` plus building the Simulation from it (what `--resume` does
before its first step). Prints one JSON object (on the root).
"""
import argparse
import json
import os
import shutil
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))
sys.path.insert(0, HERE)

from decomposition import make_domain                  # noqa: E402
from pdem.checkpoint import Checkpoint, Checkpointer   # noqa: E402
from pdem.scene import load_scene                      # noqa: E402
from pdem.simulation import Simulation                 # noqa: E402
from thermal_cost import scene_text                    # noqa: E402  (the peers' sheared box, N particles)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=100000, help="particles (a random packing at phi = 0.55)")
    parser.add_argument("--steps", type=int, default=50, help="DEM steps timed")
    parser.add_argument("--thermal", choices=("none", "lumped", "radial"), default="none")
    parser.add_argument("--shells", type=int, default=10)
    args = parser.parse_args()
    text = scene_text(None, args.n, args.thermal, args.shells)
    # one folder for all ranks of this launch (they share the launcher as parent)
    folder = os.path.join(tempfile.gettempdir(), f"pdem-checkpoint-cost-{os.getppid()}")
    os.makedirs(folder, exist_ok=True)
    scene = load_scene(text=text, overrides=[f"output.file={json.dumps(os.path.join(folder, 'bench.h5'))}"])
    domain = make_domain(scene)
    sim = Simulation(scene, domain)
    sim.run(10)                                     # compile and settle
    t0 = time.perf_counter()
    sim.run(args.steps)
    step = domain.max((time.perf_counter() - t0) / args.steps)
    checkpointer = Checkpointer(scene, domain)
    t0 = time.perf_counter()
    checkpointer.write(sim, None)
    write = domain.max(time.perf_counter() - t0)
    path = checkpointer.last_path
    t0 = time.perf_counter()
    resumed = Simulation(scene, domain, checkpoint=Checkpoint(path))
    read = domain.max(time.perf_counter() - t0)
    size = os.path.getsize(path)
    if domain.is_root:
        n = sim.n_global
        print(json.dumps({
            "n_particles": n, "ranks": domain.size, "thermal": args.thermal,
            "shells": args.shells if args.thermal == "radial" else (1 if args.thermal == "lumped" else 0),
            "bytes_per_particle": round(size / n, 1), "seconds_per_step": step,
            "write_seconds": write, "read_seconds": read,
            "write_in_steps": round(write / step, 1), "read_in_steps": round(read / step, 1),
            "resumed_step": resumed.step_count,
        }, indent=1))
        shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
