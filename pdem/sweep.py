"""Sweeps: one base scene, fixed overrides and axes over scene keys; every point a run
with its own results file under DIR/points/, resumable, and one table of steady-state
averages with standard errors (DIR/table.csv, DIR/table.h5).

Sweep file (TOML):
    scene = "../../scenes/sheared_box.toml"     # relative to the sweep file
    zip = false             # true: all axes advance together; a list: those axes do (product with the rest)
    ranks = 1                                   # ranks per point
    [set]
    "integration.steps" = 200000
    [axes]
    "shear.gdot_star" = [1e-4, 1e-3, 1e-2]
    biot = {logspace = [-5, 1, 7]}              # groups may be named bare
    "thermal.peclet" = {linspace = [0.1, 1.0, 4]}
"""
import csv
import itertools
import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field

import numpy as np

from .errors import SceneError

# the dimensionless groups a sweep may name without their section
GROUP_KEYS = {"peclet": "thermal.peclet", "biot": "thermal.biot", "gdot_star": "shear.gdot_star",
              "volume_fraction": "particles.volume_fraction", "friction": "contact.friction",
              "restitution": "contact.restitution"}
SWEEP_KEYS = ("scene", "zip", "ranks", "set", "axes", "name", "checkpoint_minutes")
DEFAULT_CHECKPOINT_MINUTES = 10.0


@dataclass
class Point:
    index: int
    values: dict                    # swept key -> value
    overrides: list                 # "section.key=value" (fixed + swept)
    scene: object = None
    name: str = ""

    @property
    def label(self):
        return ", ".join(f"{k}={_short(v)}" for k, v in self.values.items())


@dataclass
class Sweep:
    path: str
    scene_path: str
    axes: dict
    fixed: dict
    zip: bool
    ranks: int
    checkpoint_minutes: float
    points: list = field(default_factory=list)
    text: str = ""


def _short(value):
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def _error(path, key, value, why):
    return SceneError(f"{os.path.basename(path)}: {key}", value, why)


def _full_key(path, key):
    key = GROUP_KEYS.get(key, key)
    if len(key.split(".")) != 2:
        raise _error(path, key, "...", "axes and [set] keys are section.key (or a group: "
                     + ", ".join(GROUP_KEYS) + ")")
    return key


def _axis_values(path, key, spec):
    if isinstance(spec, list):
        if not spec:
            raise _error(path, f"axes.{key}", spec, "needs at least one value")
        return spec
    if isinstance(spec, dict) and len(spec) == 1:
        (kind, args), = spec.items()
        if kind in ("linspace", "logspace"):
            if not (isinstance(args, list) and len(args) == 3 and isinstance(args[2], int) and args[2] >= 1
                    and all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args[:2])):
                raise _error(path, f"axes.{key}", spec, f"{kind} takes [start, stop, count] (count an integer >= 1)")
            space = np.linspace if kind == "linspace" else np.logspace
            return [float(v) for v in space(float(args[0]), float(args[1]), args[2])]
    raise _error(path, f"axes.{key}", spec, "give a list of values, {linspace = [a, b, n]} or "
                 "{logspace = [a, b, n]} (exponents of 10)")


def default_out(path):
    """A folder beside the sweep file, named after it (fig3_9/sweep_small.toml -> fig3_9/sweep_small/)."""
    return os.path.splitext(os.path.abspath(path))[0]


def load_sweep(path, out_dir=None):
    """Parse the sweep file and every point's scene (writing under out_dir/points/, by
    default default_out(path)); any invalid point is refused now, naming the point and the key."""
    from .api import _override_text
    from .derive import check_start_file
    from .scene import load_scene
    try:
        with open(path, "rb") as fh:
            text = fh.read().decode()
        raw = tomllib.loads(text)
    except FileNotFoundError:
        raise SceneError("SWEEP", path, "file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise SceneError("SWEEP", path, f"not valid TOML ({err})") from None
    for key in raw:
        if key not in SWEEP_KEYS:
            raise _error(path, key, raw[key], "unknown key; a sweep has: " + ", ".join(SWEEP_KEYS))
    if not isinstance(raw.get("scene"), str):
        raise _error(path, "scene", raw.get("scene"), "required: the base scene file, relative to the sweep file")
    here = os.path.dirname(os.path.abspath(path))
    scene_path = os.path.normpath(os.path.join(here, raw["scene"]))
    fixed = {_full_key(path, k): v for k, v in (raw.get("set") or {}).items()}
    axes_raw = raw.get("axes") or {}
    if not isinstance(axes_raw, dict) or not axes_raw:
        raise _error(path, "axes", axes_raw, "required: a table of scene keys and their values")
    axes = {_full_key(path, k): _axis_values(path, k, v) for k, v in axes_raw.items()}
    zipped = raw.get("zip", False)
    if isinstance(zipped, list):
        zipped = [_full_key(path, k) for k in zipped]
        missing = [k for k in zipped if k not in axes]
        if missing or len(zipped) < 2:
            raise _error(path, "zip", raw["zip"], f"names axes to advance together (at least two); "
                         f"not axes: {', '.join(missing) or '-'}")
    elif not isinstance(zipped, bool):
        raise _error(path, "zip", zipped, "true (all axes advance together), false (product), or a list of axes")
    ranks = raw.get("ranks", 1)
    if not isinstance(ranks, int) or ranks < 1:
        raise _error(path, "ranks", ranks, "ranks per point must be an integer >= 1")
    minutes = raw.get("checkpoint_minutes", DEFAULT_CHECKPOINT_MINUTES)
    if not isinstance(minutes, (int, float)) or minutes < 0:
        raise _error(path, "checkpoint_minutes", minutes, "minutes between checkpoints of a point, >= 0")
    together = list(axes) if zipped is True else (zipped or [])
    lengths = {k: len(axes[k]) for k in together}
    if len(set(lengths.values())) > 1:
        raise _error(path, "zip", raw.get("zip"), f"zipped axes need equal lengths, got {lengths}")
    # one compound axis of the zipped keys, the product with every other axis
    compound = [dict(zip(together, values)) for values in zip(*(axes[k] for k in together))] if together else [{}]
    others = [k for k in axes if k not in together]
    combos = []
    for first in compound:
        for rest in itertools.product(*(axes[k] for k in others)):
            merged = {**first, **dict(zip(others, rest))}
            combos.append(tuple(merged[k] for k in axes))
    sweep = Sweep(os.path.abspath(path), scene_path, axes, fixed, together, ranks, float(minutes), text=text)
    out_dir = os.path.abspath(out_dir or default_out(path))
    width = max(3, len(str(len(combos) - 1)))
    base = [_override_text(k, v) for k, v in fixed.items()]
    if minutes > 0 and "checkpoint.wall_interval" not in fixed:
        base.append(f"checkpoint.wall_interval={float(minutes)}")
    for index, combo in enumerate(combos):
        values = dict(zip(axes, combo))
        name = f"p{index:0{width}d}"
        out = os.path.join(out_dir, "points", name + ".h5")
        overrides = base + [_override_text(k, v) for k, v in values.items()]
        point = Point(index, values, overrides, name=name)
        try:
            point.scene = load_scene(scene_path, overrides + [f"output.file={json.dumps(out)}"])
            check_start_file(point.scene)       # a particle file's pairs and ids too, before anything runs
        except SceneError as err:
            raise SceneError(f"point {index} ({point.label}): {err.key}", err.value, err.allowed) from None
        sweep.points.append(point)
    return sweep


# --- the state of a point on disk
def point_file(out_dir, point):
    return os.path.join(out_dir, "points", point.name + ".h5")


def _physics_text(scene):
    """The scene without the keys that may differ between a run and its resumption."""
    raw = {s: dict(t) for s, t in scene.raw.items() if s not in ("output", "checkpoint")}
    raw.get("integration", {}).pop("steps", None)
    return json.dumps(raw, sort_keys=True, default=str)


def point_status(sweep, point, out_dir):
    """('done' | 'resume' | 'partial' | 'new', the newest checkpoint for 'resume')."""
    from .checkpoint import list_checkpoints
    path = point_file(out_dir, point)
    if os.path.exists(path):
        from .results import open_results
        try:
            done = open_results(path)
        except SceneError:
            return "new", None
        from .scene import load_scene
        ran = load_scene(text=done.scene_text, source_dir=os.path.dirname(sweep.scene_path))
        wanted = point.scene
        if _physics_text(ran) != _physics_text(wanted):
            raise SceneError(f"point {point.index} ({point.label})", path,
                             "was run with other settings (the sweep file changed); use another --out")
        if ran.integration.steps >= wanted.integration.steps:
            return "done", None
        return "new", None          # more steps asked: no end-of-run checkpoint, so the point reruns
    checkpoints = list_checkpoints(path)
    if checkpoints:
        return "resume", checkpoints[-1][1]
    return ("partial" if os.path.exists(path + ".partial") else "new"), None


def _run_command(sweep, point, out_dir, status, ref):
    """The `pdem run` command of one point (prefixed by mpiexec for several ranks)."""
    path = point_file(out_dir, point)
    cmd = [sys.executable, "-m", "pdem", "run"]
    steps = point.scene.integration.steps
    if status == "resume":
        cmd += ["--resume", ref, "--out", path, "--steps", str(steps)]
    else:
        cmd += [sweep.scene_path, "--out", path]
        for item in point.overrides:
            cmd += ["--set", item]
    if sweep.ranks > 1:
        mpiexec = os.path.join(os.path.dirname(sys.executable), "mpiexec")
        cmd = [mpiexec if os.path.exists(mpiexec) else "mpiexec", "-n", str(sweep.ranks)] + cmd
    return cmd


class _PointBar:
    def __init__(self, total, done):
        self.bar = None
        self.total, self.done = total, done
        if sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, initial=done, unit="point", dynamic_ncols=True)

    def advance(self, line):
        self.done += 1
        if self.bar is not None:
            self.bar.write(line)
            self.bar.update(1)
        else:
            print(f"[{self.done}/{self.total}] {line}", file=sys.stderr, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run_local(sweep, out_dir, jobs, points=None):
    """Run the points not done with `jobs` concurrent processes. SIGINT/SIGTERM: every
    running point writes a checkpoint and stops (the sweep resumes them next time)."""
    os.makedirs(os.path.join(out_dir, "points"), exist_ok=True)
    todo, n_done = [], 0
    for point in points or sweep.points:
        status, ref = point_status(sweep, point, out_dir)
        if status == "done":
            n_done += 1
        else:
            todo.append((point, status, ref))
    total = n_done + len(todo)
    bar = _PointBar(total, n_done)
    if n_done:
        print(f"pdem sweep: {n_done} of {total} points already done, {len(todo)} to run", file=sys.stderr)
    running = {}
    failed = []
    stopping = []

    def stop(signum, frame):
        stopping.append(signum)
        for proc, _ in running.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)     # each point checkpoints and exits with 75

    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGUSR1)}
    try:
        queue = list(todo)
        while queue or running:
            while queue and len(running) < jobs and not stopping:
                point, status, ref = queue.pop(0)
                log = open(os.path.join(out_dir, "points", point.name + ".log"), "a")
                cmd = _run_command(sweep, point, out_dir, status, ref)
                log.write(f"$ {shlex.join(cmd)}\n")
                log.flush()
                proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
                running[point.index] = (proc, point)
                log.close()
            time.sleep(0.05)
            for index, (proc, point) in list(running.items()):
                code = proc.poll()
                if code is None:
                    continue
                del running[index]
                if code == 0:
                    bar.advance(f"{point.name} done ({point.label})")
                elif code == 75:
                    print(f"pdem sweep: {point.name} stopped with a checkpoint; run the sweep again to resume it",
                          file=sys.stderr)
                else:
                    failed.append(point)
                    last = _last_line(os.path.join(out_dir, "points", point.name + ".log"))
                    bar.advance(f"{point.name} FAILED (exit {code}, {point.label}): {last}")
            if stopping and not running:
                break
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        bar.close()
    return failed, bool(stopping)


def _last_line(path):
    try:
        with open(path) as fh:
            lines = [l.strip() for l in fh if l.strip()]
        return lines[-1] if lines else ""
    except OSError:
        return ""


def run_point(sweep, point, out_dir, comm=None):
    """One point in this process (on the ranks of `comm`, default all of the job's):
    skipped when done, resumed from its newest checkpoint when there is one."""
    from .checkpoint import Checkpoint
    from .cli import _resume_scene_from, run_scene
    status, ref = point_status(sweep, point, out_dir)
    if status == "done":
        return "done"
    if status == "resume":
        checkpoint = Checkpoint(ref)
        scene = _resume_scene_from(checkpoint, [f"output.file={json.dumps(point_file(out_dir, point))}",
                                                f"integration.steps={point.scene.integration.steps}"])
    else:
        checkpoint, scene = None, point.scene
    run_scene(scene, checkpoint, comm=comm, quiet=True)
    return "ran"


def run_packed(sweep, out_dir, comm):
    """Points on sub-communicators of `sweep.ranks` ranks of one mpiexec job (round-robin);
    each group runs its points in-process, one after the other. A point that stops with a
    RunError (collective within its group) is reported; the others go on."""
    from decomposition.groups import Groups
    from .errors import RunError
    groups = Groups(comm, sweep.ranks)
    if groups.is_world_root:
        os.makedirs(os.path.join(out_dir, "points"), exist_ok=True)
    groups.barrier()
    failed = []
    for point in sweep.points[groups.index::groups.count] if groups.index is not None else []:
        try:
            if run_point(sweep, point, out_dir, groups.group) == "ran" and groups.is_group_root:
                print(f"pdem sweep: {point.name} done ({point.label}) on group {groups.index} "
                      f"({groups.size} ranks)", file=sys.stderr, flush=True)
        except RunError as err:
            failed.append(point)
            if groups.is_group_root:
                print(f"pdem sweep: {point.name} FAILED ({point.label}): {err}", file=sys.stderr, flush=True)
    groups.barrier()
    all_failed = groups.gather([p.index for p in failed])
    by_index = {p.index: p for p in sweep.points}
    return ([by_index[i] for part in all_failed for i in part] if all_failed is not None else []), False


SLURM_TEMPLATE = """#!/bin/bash
# pdem sweep as a SLURM array job: one array task per point ({n} points), each resumable.
#   sbatch {script}
# SLURM sends SIGUSR1 to the tasks 300 s before the time limit (--signal=USR1@300): the
# point writes a checkpoint, exits with 75 and the task requeues itself; the next start
# resumes from the newest checkpoint (a finished point is skipped). Each task rebuilds
# {table} when its point is done (the last to finish writes it complete; or run
# `pdem sweep {sweep} --out {out} --table-only`).
#SBATCH --job-name={name}
#SBATCH --array=0-{last}
#SBATCH --ntasks={ranks}
#SBATCH --cpus-per-task=1
#SBATCH --time={time}
#SBATCH --signal=USR1@300
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output={out}/points/slurm-%A_%a.log
set -uo pipefail
module load python openmpi 2>/dev/null || true
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1
cd {cwd}
srun --mpi=pmix -n {ranks} {python} -m pdem sweep {sweep} --out {out} --point "$SLURM_ARRAY_TASK_ID"
status=$?
if [ "$status" -eq 75 ]; then scontrol requeue "$SLURM_JOB_ID"; exit 0; fi
exit "$status"
"""


def write_slurm(sweep, out_dir, time_limit="24:00:00"):
    os.makedirs(os.path.join(out_dir, "points"), exist_ok=True)
    script = os.path.join(out_dir, "sweep.slurm")
    text = SLURM_TEMPLATE.format(
        n=len(sweep.points), script=shlex.quote(script), table=os.path.join(out_dir, "table.csv"),
        name=re.sub(r"[^A-Za-z0-9_.-]", "_", os.path.splitext(os.path.basename(sweep.path))[0]),
        last=len(sweep.points) - 1, ranks=sweep.ranks, time=time_limit, out=shlex.quote(out_dir),
        cwd=shlex.quote(os.getcwd()), python=shlex.quote(sys.executable), sweep=shlex.quote(sweep.path))
    with open(script, "w") as fh:
        fh.write(text)
    os.chmod(script, 0o755)
    return script


# --- the table
def _groups(scene):
    """The dimensionless groups of a point, from its derived scene."""
    d = scene.derived
    th = d.thermal
    out = {"peclet": th.peclet if th is not None else math.nan,
           "biot": th.biot if th is not None else math.nan,
           "pi1": th.peclet / th.biot if th is not None and th.biot > 0 else math.nan,
           "pi2": d.pi2 if scene.radiation.model != "none" else math.nan,
           "gdot_star": d.gdot_star, "volume_fraction": d.volume_fraction}
    return out


def point_row(sweep, point, out_dir):
    """One table row: swept values, groups, <q>_mean/_err/_start, status."""
    from .results import REPORTED, open_results
    row = {"point": point.name}
    row.update({key: value for key, value in point.values.items()})
    row.update(_groups(point.scene))
    path = point_file(out_dir, point)
    averages = {}
    if os.path.exists(path):
        res = open_results(path)
        averages = res.averages()
        drifting = [name for name, a in averages.items() if not a.steady and not name.endswith("_star")]
        row["status"] = "done" if not drifting else f"done (not steady: {' '.join(drifting)})"
        row["steps"] = int(res.series["step"][-1])
    else:
        row["status"] = "pending" if not os.path.exists(path + ".partial") else "incomplete"
        row["steps"] = 0
    d = point.scene.derived
    p = averages.get("pressure")
    # the inertial number I = gamma d / sqrt(p / rho_p) and the contact pressure p d / k_n (4.20)
    if p is not None and p.mean > 0 and d.shear_rate > 0:
        inertial = d.shear_rate * d.mean_diameter / math.sqrt(p.mean / d.density)
        row["inertial_number"], row["inertial_number_err"] = inertial, 0.5 * inertial * p.error / p.mean
    else:
        row["inertial_number"], row["inertial_number_err"] = math.nan, math.nan
    if p is not None:
        scale = d.mean_diameter / d.k_n
        row["pressure_star_mean"], row["pressure_star_err"] = p.mean * scale, p.error * scale
    else:
        row["pressure_star_mean"], row["pressure_star_err"] = math.nan, math.nan
    for name in REPORTED:
        a = averages.get(name)
        row[f"{name}_mean"] = a.mean if a is not None else math.nan
        row[f"{name}_err"] = a.error if a is not None else math.nan
        row[f"{name}_start"] = a.start_step if a is not None else -1
        row[f"{name}_n_independent"] = a.n_independent if a is not None else 0.0
    return row


def write_table(sweep, out_dir):
    """DIR/table.csv and DIR/table.h5 (one dataset per column under /table), each
    written to a temporary name and renamed (a reader never sees half a table)."""
    import h5py
    rows = [point_row(sweep, point, out_dir) for point in sweep.points]
    columns = list(rows[0])
    for row in rows[1:]:
        columns += [c for c in row if c not in columns]
    csv_path = os.path.join(out_dir, "table.csv")
    tmp = f"{csv_path}.{os.getpid()}.tmp"
    with open(tmp, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    os.replace(tmp, csv_path)
    h5_path = os.path.join(out_dir, "table.h5")
    tmp = f"{h5_path}.{os.getpid()}.tmp"
    with h5py.File(tmp, "w") as f:
        f.attrs["sweep"] = sweep.text
        f.attrs["sweep_file"] = sweep.path
        f.attrs["base_scene"] = sweep.scene_path
        f.attrs["swept_keys"] = json.dumps(list(sweep.axes))
        group = f.create_group("table")
        for column in columns:
            values = [row.get(column) for row in rows]
            if all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                   for v in values if v is not None):
                group[column] = np.array([math.nan if v is None else v for v in values], dtype=np.float64)
            else:
                group[column] = np.array(["" if v is None else str(v) for v in values], dtype=h5py.string_dtype())
    os.replace(tmp, h5_path)
    return csv_path, h5_path, rows


def read_table(path):
    """A sweep table (CSV or the HDF5 twin) as {column: numpy array}."""
    if path.endswith(".h5"):
        import h5py
        with h5py.File(path, "r") as f:
            return {k: (v[()].astype(str) if v.dtype.kind == "O" else v[()]) for k, v in f["table"].items()}
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise SceneError("TABLE", path, "has no rows")
    out = {}
    for column in rows[0]:
        values = [row[column] for row in rows]
        try:
            out[column] = np.array([float(v) if v != "" else math.nan for v in values])
        except ValueError:
            out[column] = np.array(values)
    return out
