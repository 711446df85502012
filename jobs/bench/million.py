"""The million-particle run: a Lees-Edwards box at phi = 0.58 with radial thermal
(10 shells) and radiation (defaults), on the ranks mpiexec gives it. Prints one JSON
object: setup time (start state per slab, lists, models), peak memory per rank and
per particle, the bytes each model's arrays hold per owned particle, and the time per
step of each phase (DEM, thermal, radiation) over the steps run.

    mpiexec -n 2 python -m mpi4py jobs/bench/million.py [--n 1000000] [--steps 20] [--coupling 10]

--coupling K: a thermal step (with radiation) every K DEM steps, so a short run sees
every model; the first K steps (to the first thermal step, which computes the view
factors) are timed on their own, then --steps more by phase. --no-radiation /
--no-thermal drop models; --shadowing beams the radiation's beams.
"""
import argparse
import json
import math
import resource
import time

import numpy as np


def scene_text(n, phi, thermal, radiation, coupling, shadowing="points"):
    edge = (n * math.pi / 6.0 / phi) ** (1.0 / 3.0)
    text = (f'[particles]\ncount = {n}\ndiameter = 1e-3\ndensity = 2500.0\nseed = 5\n'
            f'[box]\nboundary = "lees_edwards"\nsize = [{edge * 1e-3!r}, {edge * 1e-3!r}, {edge * 1e-3!r}]\n'
            '[shear]\nrate = 10.0\ngdot_star = 0.01\n[contact]\nfriction = 0.5\n')
    if thermal:
        text += (f'[thermal]\nmodel = "radial"\nshells = 10\npeclet = 1.0\nbiot = 1.0\nconductivity = 1.0\n'
                 f'top_temperature = 1200.0\nbottom_temperature = 1000.0\nfixed_region_thickness = 2e-3\n'
                 f'coupling_interval = {coupling}\n')
    if radiation:
        text += f'[radiation]\nmodel = "view_factor"\nemissivity = 0.8\nshadowing = "{shadowing}"\n'
    return text


def array_bytes(obj, seen=None, depth=0):
    """Bytes of the numpy arrays an object holds (attributes, tuples, lists, dicts)."""
    seen = set() if seen is None else seen
    if id(obj) in seen or depth > 4:
        return 0
    seen.add(id(obj))
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, dict):
        return sum(array_bytes(v, seen, depth + 1) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(array_bytes(v, seen, depth + 1) for v in obj)
    if hasattr(obj, "__dict__"):
        return sum(array_bytes(v, seen, depth + 1) for v in vars(obj).values())
    return 0


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--phi", type=float, default=0.58)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--coupling", type=int, default=10)
    parser.add_argument("--no-thermal", action="store_true")
    parser.add_argument("--no-radiation", action="store_true")
    parser.add_argument("--shadowing", default="points", choices=("points", "beams"))
    parser.add_argument("--ghost-transport", default="auto", choices=("auto", "messages"),
                        help="decomposition.ghost_transport (auto: a shared window between ranks of a node)")
    args = parser.parse_args()
    from mpi4py import MPI
    from decomposition import make_domain
    from pdem.scene import load_scene
    from pdem.simulation import Simulation
    comm = MPI.COMM_WORLD
    thermal = not args.no_thermal
    radiation = thermal and not args.no_radiation
    import radiation.model, thermal.model  # noqa: F401  the libraries a run imports, before its arrays
    rss_libraries = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    t0 = time.perf_counter()
    scene = load_scene(text=scene_text(args.n, args.phi, thermal, radiation, args.coupling, args.shadowing)
                       + f'[decomposition]\nghost_transport = "{args.ghost_transport}"\n')
    sim = Simulation(scene, make_domain(scene, comm))
    setup = comm.allreduce(time.perf_counter() - t0, op=MPI.MAX)
    rss_setup = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    # the first window ends with the first thermal step, which computes the view factors
    # (and compiles what the numba cache lacks: rerun for clean figures)
    t_first = time.perf_counter()
    sim.run(args.coupling if thermal else 1)
    first = comm.allreduce(time.perf_counter() - t_first, op=MPI.MAX)
    rss_first = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    for key in sim.timers:
        sim.timers[key] = 0.0
    t1 = time.perf_counter()
    sim.run(args.steps)
    wall = comm.allreduce(time.perf_counter() - t1, op=MPI.MAX)
    n_owned = sim.state.n_owned
    parts = {"dem": array_bytes(sim.state) + array_bytes(sim.nlist) + array_bytes(sim.contacts)
             + sum(array_bytes(getattr(sim, k)) for k in ("force", "torque", "disp")),
             "thermal": array_bytes(sim.thermal) - (array_bytes(sim.radiation) if radiation else 0) if thermal else 0,
             "radiation": array_bytes(sim.radiation) if radiation else 0}
    gathered = comm.gather((n_owned, parts, rss_setup, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
                            dict(sim.timers), rss_libraries, rss_first), root=0)
    if comm.rank == 0:
        owned = sum(g[0] for g in gathered)
        timers = {k: max(g[4][k] for g in gathered) / args.steps for k in gathered[0][4]}
        out = {"particles": owned, "ranks": comm.size, "steps": args.steps, "coupling_interval": args.coupling,
               "models": ["dem"] + (["thermal radial 10"] if thermal else []) + (["radiation"] if radiation else []),
               "setup_seconds": round(setup, 1),
               "first_window_seconds (to the first thermal step, view factors included)": round(first, 2),
               "peak_rss_bytes_per_rank": [g[3] for g in gathered],
               "peak_rss_bytes_per_particle": sum(g[3] for g in gathered) / owned,
               "rss_of_interpreter_and_libraries_bytes_per_particle": sum(g[5] for g in gathered) / owned,
               "rss_after_setup_bytes_per_particle": sum(g[2] for g in gathered) / owned,
               "rss_after_first_window_bytes_per_particle": sum(g[6] for g in gathered) / owned,
               "array_bytes_per_particle": {k: sum(g[1][k] for g in gathered) / owned for k in parts},
               "seconds_per_step": round(wall / args.steps, 4),
               "particle_steps_per_second": owned * args.steps / wall,
               "seconds_per_step_by_phase (slowest rank)": {k: round(v, 4) for k, v in timers.items()}}
        print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
