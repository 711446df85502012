"""The setup of a large random packing against a DEM step of the same system, one
process: the Lees-Edwards box of million.py (phi 0.58, DEM alone) is built from its
seed (pdem.packing.blocked_packing, blocks along z, faces healed), then stepped.
Prints one JSON object: the packing's seconds, the seconds per DEM step, their ratio
(the packing in DEM steps), the largest overlap left and the peak memory.

    python jobs/bench/packing_speed.py [--n 1000000] [--steps 20]

The numba cache should be warm (run it once, or any test run, first): a cold cache
adds the compilation of the packing kernels to the first figure.
"""
import argparse
import json
import resource
import time

import numpy as np

from million import scene_text


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=1_000_000)
    parser.add_argument("--phi", type=float, default=0.58)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args()
    from pdem import simulation
    from pdem.scene import load_scene
    from decomposition import make_domain
    timed = {}
    build = simulation.initial_state

    def timed_initial_state(*a, **k):
        t = time.perf_counter()
        state = build(*a, **k)
        timed["packing"] = time.perf_counter() - t
        return state

    simulation.initial_state = timed_initial_state
    scene = load_scene(text=scene_text(args.n, args.phi, False, False, 1))
    t0 = time.perf_counter()
    sim = simulation.Simulation(scene, make_domain(scene, None))
    setup = time.perf_counter() - t0
    x, r = sim.state.x[:sim.state.n_owned], sim.state.radius[:sim.state.n_owned]
    from scipy.spatial import cKDTree
    box = np.asarray(scene.derived.box)
    pairs = cKDTree(x, boxsize=box).query_pairs(2.0 * r.max(), output_type="ndarray")
    gap = np.linalg.norm((x[pairs[:, 0]] - x[pairs[:, 1]] + 0.5 * box) % box - 0.5 * box, axis=1)
    overlap = float(np.max((r[pairs[:, 0]] + r[pairs[:, 1]] - gap) / (2.0 * np.minimum(r[pairs[:, 0]], r[pairs[:, 1]]))))
    sim.run(2)                                         # the first steps compile what the cache lacks
    t1 = time.perf_counter()
    sim.run(args.steps)
    step = (time.perf_counter() - t1) / args.steps
    print(json.dumps({"n": args.n, "phi": args.phi, "packing_seconds": round(timed["packing"], 1),
                      "setup_seconds": round(setup, 1), "dem_step_seconds": round(step, 4),
                      "packing_in_dem_steps": round(timed["packing"] / step, 1),
                      "largest_overlap_d": overlap, "tolerance_d": scene.particles.overlap_tolerance,
                      "peak_rss_bytes_per_particle": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
                                                           * 1024 / args.n)}, indent=1))


if __name__ == "__main__":
    main()
