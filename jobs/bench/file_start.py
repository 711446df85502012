"""Reading a start-state file per slab: the time and the memory each rank spends to
load a scene with `particles.file` (the root's scan) and take its slab of the file
(an HDF5 file in hyperslabs on every rank, a text file parsed by the root and
scattered), against reading the whole file on one process. Prints one JSON object.

    python jobs/bench/file_start.py --write DIR [--n 1000000]       # DIR/start.h5, .csv and .data
    mpiexec -n 2 python -m mpi4py jobs/bench/file_start.py DIR/start.h5
    python jobs/bench/file_start.py DIR/start.h5 --whole            # the whole file, one process

The state written is a simple-cubic lattice at phi 0.5 with random velocities and a T
column, rows shuffled (so no slab is a contiguous block of the file).
"""
import argparse
import json
import os
import resource
import time

import numpy as np


def peak_rss():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024.0


def write(folder, n):
    from types import SimpleNamespace
    from conftest import write_state_file
    side = int(round(n ** (1.0 / 3.0)))
    n = side ** 3
    d = 1e-3
    spacing = d * (np.pi / 6.0 / 0.5) ** (1.0 / 3.0)
    grid = (np.stack(np.meshgrid(*[np.arange(side)] * 3, indexing="ij"), -1).reshape(-1, 3) + 0.5) * spacing
    rng = np.random.default_rng(1)
    state = SimpleNamespace(x=grid, v=rng.normal(0, 0.01, (n, 3)), omega=np.zeros((n, 3)),
                            radius=np.full(n, 0.5 * d), ids=np.arange(n))
    order = rng.permutation(n)
    box = [side * spacing] * 3
    os.makedirs(folder, exist_ok=True)
    for ext in ("h5", "csv", "data"):
        write_state_file(os.path.join(folder, f"start.{ext}"), state, box, 300.0 + rng.uniform(0, 10, n), order)
    with open(os.path.join(folder, "box.json"), "w") as fh:
        json.dump(box, fh)
    return {"written": folder, "n": n}


def read(path, whole):
    from decomposition import make_domain, world
    from pdem.box import Box
    from pdem.scene import load_scene
    from pdem.simulation import file_slab
    comm, size, rank = world()
    with open(os.path.join(os.path.dirname(path), "box.json")) as fh:
        box = json.load(fh)
    text = (f'[particles]\narrangement = "file"\nfile = "{os.path.abspath(path)}"\ndensity = 2500.0\n'
            f'[box]\nboundary = "lees_edwards"\nsize = {box}\n[shear]\nrate = 10.0\ngdot_star = 0.01\n')
    # imports and the compiled wrap first: the figure is the reading's own memory
    import importlib
    for module in ("h5py", "scipy.spatial"):
        importlib.import_module(module)
    from pdem.box import wrap_all
    wrap_all(np.zeros((1, 3)), np.zeros((1, 3)), np.ones(3), True, 0.0, 0.0)
    load_scene(text=text.replace(f'arrangement = "file"\nfile = "{os.path.abspath(path)}"\n', "count = 10\ndiameter = 1e-3\n"))
    base = peak_rss()
    t0 = time.perf_counter()
    if whole:
        from pdem.particles import read_state_file
        state = read_state_file(os.path.abspath(path))
        rows, t_scan = len(state.radius), 0.0
    else:
        scene = load_scene(text=text, comm=comm)
        t_scan = time.perf_counter() - t0
        d = scene.derived
        piece = file_slab(scene, Box(d.box, "lees_edwards", d.shear_rate), make_domain(scene, comm))
        rows = len(piece.radius)
    seconds = time.perf_counter() - t0
    out = {"rank": rank, "ranks": size, "rows": rows, "seconds": round(seconds, 3), "scan_seconds": round(t_scan, 3),
           "peak_rss_added_MB": round((peak_rss() - base) / 1e6, 1)}
    everyone = comm.gather(out, root=0) if comm is not None else [out]
    if rank == 0:
        n = sum(o["rows"] for o in everyone) if not whole else rows
        for o in everyone:
            o["added_bytes_per_particle"] = round(o["peak_rss_added_MB"] * 1e6 / n, 1)
        print(json.dumps({"file": path, "n": n, "whole": whole, "ranks": everyone}, indent=1))


def main():
    import sys
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "tests"))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("path", nargs="?", help="the start-state file to read")
    parser.add_argument("--write", help="write DIR/start.h5, DIR/start.csv and DIR/start.data (LAMMPS)")
    parser.add_argument("--n", type=int, default=1000000)
    parser.add_argument("--whole", action="store_true", help="read the whole file on this process")
    args = parser.parse_args()
    if args.write:
        print(json.dumps(write(args.write, args.n)))
    else:
        read(args.path, args.whole)


if __name__ == "__main__":
    main()
