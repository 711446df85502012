"""How the beams' lines were chosen (radiation/beams.py, BEAM_LATTICES): rank-1
lattices of M points in [0, 1)^4 (Korobov generator g: z = (1, g, g^2, g^3) mod M,
plus a shift), mapped to the unit disc x disc by the polar or the concentric map,
scored by the error of the soft blocked fraction of one blocker against 20,000
Halton lines over 3,000 random configurations (blocker at a random plane of the
beam, radius 0.2-1 of i's, k's radius 0.25-1 of i's, its centre anywhere within
reach). Prints the best lattices per M with their RMS and largest error.

    python jobs/bench/beam_lattices.py [--rays 16 32 64 128] [--shifts 30]
"""
import argparse
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", ".."))
from radiation.beams import _disc, lattice_lines  # noqa: E402


def halton(index, base):
    f, value = 1.0, 0.0
    while index > 0:
        f /= base
        value += f * (index % base)
        index //= base
    return value


def configurations(count, rng):
    s = rng.random(count)
    r_j = rng.uniform(0.2, 1.0, count)
    r_k = rng.choice([0.25, 0.5, 1.0], count)
    r_i = 0.5
    reach = r_j + (1 - s) * r_i + s * r_k
    rho, angle = rng.random(count) * reach, rng.random(count) * 2 * np.pi
    return s, r_i, r_j, r_k, rho * np.cos(angle), rho * np.sin(angle)


def soft_blocked(lines, config):
    """The blocked share of each configuration's beam with the soft edge of beams.py."""
    ax, ay, bx, by = lines
    s, r_i, r_j, r_k, c1, c2 = config
    wa, wb = (1 - s) * r_i, s * r_k
    tube = 4.0 * r_j * np.sqrt((wa ** 2 + wb ** 2) / len(ax))
    px = wa[:, None] * ax[None, :] + wb[:, None] * bx[None, :] - c1[:, None]
    py = wa[:, None] * ay[None, :] + wb[:, None] * by[None, :] - c2[:, None]
    return np.clip(0.5 - (px ** 2 + py ** 2 - r_j[:, None] ** 2) / tube[:, None], 0, 1).mean(1)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rays", type=int, nargs="+", default=[16, 32, 64, 128])
    parser.add_argument("--shifts", type=int, default=30)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    config = configurations(3000, rng)
    u = np.array([[halton(m + 1, b) for b in (2, 3, 5, 7)] for m in range(20000)])
    reference = soft_blocked((*_disc(u[:, 0], u[:, 1], "polar"), *_disc(u[:, 2], u[:, 3], "polar")), config)
    out = {}
    for rays in args.rays:
        best = []
        for g in range(1, rays):
            if math.gcd(g, rays) != 1:
                continue
            for _ in range(args.shifts):
                shift = tuple(float(v) for v in rng.random(4))
                for mapping in ("polar", "concentric"):
                    error = soft_blocked(lattice_lines(rays, g, shift, mapping), config) - reference
                    best.append((float(np.sqrt(np.mean(error ** 2))), float(np.abs(error).max()), g, shift, mapping))
        best.sort()
        out[rays] = [{"rms": b[0], "max": b[1], "generator": b[2], "shift": b[3], "map": b[4]} for b in best[:3]]
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
