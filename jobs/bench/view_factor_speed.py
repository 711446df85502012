"""Time of one view-factor update per particle against listing the same pairs with
scipy's cKDTree, on one bed, in one invocation (ratios, not absolute times, are what
compare across machines).

The bed: a random packing at phi = 0.55 of 1,600 spheres (d = 1), tiled 2 x 2 x 2 into
a periodic box of 12,800; the update is radiation.view_factors' kernel
(row_view_factors: every owned particle's neighbours within the cutoff, nearest
first, with shadowing), the pair listing cKDTree(boxsize).query_pairs(cutoff).
Also the row sums (at most 1 by construction) and, with --trace, the central
particle's row against ray tracing (tests/raytrace.py). Both shadowings (beams with
--rays lines, surface points with --points) are timed interleaved in one invocation.

    python jobs/bench/view_factor_speed.py [--points 400] [--rays 64] [--reps 5] [--solid-angle exact|fit]
        [--shadowing both|beams|points] [--trace RAYS]
"""
import argparse
import json
import math
import os
import sys
import time

import numpy as np
import scipy.spatial

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "tests"))


def bed(phi=0.55, count=1600, tiles=2, seed=4):
    from pdem.box import Box
    from pdem.scene import load_scene
    from pdem.simulation import initial_state
    edge = (count * math.pi / 6 / phi) ** (1 / 3)
    scene = load_scene(text=f'[particles]\ncount = {count}\ndiameter = 1.0\ndensity = 1.0\nseed = {seed}\n'
                            f'[box]\nboundary = "periodic"\nsize = [{edge!r}, {edge!r}, {edge!r}]\n'
                            '[contact]\nstiffness = 1e4\n')
    state = initial_state(scene, Box(scene.derived.box, "periodic"))
    L = np.array(scene.derived.box)
    x = np.concatenate([state.x % L + L * np.array(k) for k in np.ndindex(tiles, tiles, tiles)])
    return x, np.tile(state.radius, tiles ** 3), L * tiles


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--points", type=int, default=400)
    parser.add_argument("--rays", type=int, default=64, help="radiation.beam_rays")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--cutoff", type=float, default=3.0, help="centre distance in diameters")
    parser.add_argument("--solid-angle", default="exact", choices=("exact", "fit"))
    parser.add_argument("--shadowing", default="both", choices=("both", "beams", "points"))
    parser.add_argument("--trace", type=int, default=0, help="rays for the central particle's traced row")
    args = parser.parse_args()
    from radiation import view_factors
    from radiation.exact import exact_view_factor
    x, r, L = bed()
    n = len(r)
    cutoff = args.cutoff * 2.0 * r.max()
    kinds = ("beams", "points") if args.shadowing == "both" else (args.shadowing,)

    def update(kind, timing=None):
        return view_factors(x, r, box=L, surface_points=args.points, beam_rays=args.rays, cutoff=cutoff,
                            solid_angle=args.solid_angle, shadowing=kind, timings=timing)

    F = {kind: update(kind) for kind in kinds}       # compiles
    times = {kind: [] for kind in kinds}
    listing = []
    for _ in range(args.reps):                      # interleaved
        for kind in kinds:
            timing = {}
            F[kind] = update(kind, timing)
            times[kind].append(timing["rows"])
        t1 = time.perf_counter()
        tree = scipy.spatial.cKDTree(x, boxsize=L)
        pairs = tree.query_pairs(cutoff, output_type="ndarray")
        listing.append(time.perf_counter() - t1)
    out = {"particles": n, "surface_points": args.points, "beam_rays": args.rays, "cutoff_d": args.cutoff,
           "solid_angle": args.solid_angle, "pairs_within_cutoff_per_particle": 2 * len(pairs) / n,
           "ckdtree_pairs_us_per_particle": 1e6 * float(np.median(listing)) / n}
    if args.trace:
        from raytrace import ray_trace_in_periodic_bed
        i = int(np.argmin(np.linalg.norm(x - L / 2, axis=1)))
        reference = ray_trace_in_periodic_bed(x, r, L, i, args.trace, cutoff=cutoff)
        out["trace_rays"] = args.trace
    for kind in kinds:
        sums = np.asarray(F[kind].sum(axis=1)).ravel()
        row = {"update_us_per_particle": 1e6 * float(np.median(times[kind])) / n,
               "ratio_update_to_ckdtree": float(np.median(np.array(times[kind]) / np.array(listing))),
               "row_sum_max": float(sums.max()), "row_sum_mean": float(sums.mean())}
        if args.trace:
            model = F[kind][i].toarray().ravel()
            seen = (model > 0) | (reference > 0)
            error = np.abs(model - reference)[seen] / exact_view_factor(1.0, 0.5, 0.5)
            row.update(error_mean_of_touching=float(error.mean()), error_max_of_touching=float(error.max()))
        out[kind] = row
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
