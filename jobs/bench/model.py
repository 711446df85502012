#!/usr/bin/env python
"""Fit the slab communication model to a scaling.py result and project efficiency.

    python jobs/bench/scaling.py --n 50000 --ranks 1,2 > scaling.json
    python jobs/bench/model.py scaling.json --n 4000000 --aspect 1 4 16

Model (per step, per rank, K ranks, N particles, box Lx x Ly x Lz, slabs along z,
halo h, number density n):
    compute   = (N / K) t_p (1 + f_dup g)      g = ghosts / owned = 2 h K / Lz
    exchange  = 2 (a + 72 bytes x n_ghost / bw) + r log2(K)    n_ghost = 2 h Lx Ly n
    wait      = s x compute                    (ranks drift apart between syncs)
    E(K)      = (N t_p / K) / (compute + exchange + wait)
t_p comes from the one-rank run; f_dup (owned-ghost pairs are computed on both
sides), s and the exchange cost from the two-rank run (its timed ghost update and
reduction where scaling_run.py measured them, else the model's); a, bw, r are the
latency, bandwidth and reduction cost of the interconnect (defaults: shared
memory, as measured on the project machine; pass cluster values). Slabs stop
working at K = Lz / h (a slab thinner than the halo is refused).
"""
import argparse
import json
import math


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("scaling_json")
    parser.add_argument("--n", type=float, default=4e6, help="particles to project for")
    parser.add_argument("--aspect", type=float, nargs="+", default=[1.0, 4.0, 16.0], help="Lz / Lx of the box")
    parser.add_argument("--latency", type=float, default=2e-6, help="a: seconds per message")
    parser.add_argument("--bandwidth", type=float, default=5e9, help="bw: bytes per second")
    parser.add_argument("--reduce", type=float, default=2e-6, help="r: seconds per allreduce level")
    parser.add_argument("--halo", type=float, default=1.1, help="h in diameters")
    args = parser.parse_args()
    data = json.load(open(args.scaling_json))
    runs = {r["ranks"]: r for r in data["runs"]}
    one, two = runs[1], runs[2]
    t_p = one["wall_seconds"] / one["steps"] / one["n_particles"]
    steps = two["steps"]
    force_per_rank = two["seconds_per_phase"]["force"] / steps
    owned = two["n_particles"] / 2
    g2 = two["ghost_fraction"]
    force_one = one["seconds_per_phase"]["force"] / one["steps"] / one["n_particles"]
    f_dup = max(0.0, (force_per_rank / owned / force_one - 1.0) / g2) if g2 else 0.0
    comm = two["seconds_per_phase"]["communicate"] / steps
    compute2 = owned * t_p * (1 + f_dup * g2)
    n_ghost2 = g2 * owned
    exchange2 = 2 * (args.latency + 72 * n_ghost2 / 2 / args.bandwidth) + args.reduce
    measured = two.get("ghost_exchange_seconds_per_step")
    if measured is not None:          # timed by scaling_run.py: the wait is what the step lost beyond it
        exchange2 = measured + two["reduction_seconds_per_step"]
    s = max(0.0, (comm - exchange2) / compute2)
    fit = {"t_p_seconds": t_p, "f_dup": f_dup, "wait_fraction_s": s, "two_rank_exchange_seconds": exchange2,
           "measured_two_rank_efficiency_vs_capacity": two.get("efficiency_vs_capacity")}
    n_density = 0.55 * 6 / math.pi          # spheres of d = 1 at phi = 0.55
    table = []
    for aspect in args.aspect:
        lx = (args.n / n_density / aspect) ** (1 / 3)
        lz = aspect * lx
        max_k = int(lz / args.halo)
        for k in (64, 128, 256, 512, 1024, 2048, 4096):
            if k > max_k:
                table.append({"aspect": aspect, "ranks": k, "efficiency": None,
                              "note": f"slabs end at {max_k} ranks (Lz/h)"})
                continue
            g = 2 * args.halo * k / lz
            compute = args.n / k * t_p * (1 + f_dup * g)
            n_ghost = 2 * args.halo * lx * lx * n_density
            exchange = 2 * (args.latency + 72 * n_ghost / args.bandwidth) + args.reduce * math.log2(k)
            wait = s * compute
            table.append({"aspect": aspect, "ranks": k, "ghost_fraction": round(g, 3),
                          "efficiency": round(args.n * t_p / k / (compute + exchange + wait), 3)})
    json.dump({"fit": fit, "projection": table, "n": args.n}, __import__("sys").stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
