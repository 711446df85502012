"""The `pdem` command: run, validate, info, sweep, average, plot."""
import argparse
import json
import os
import sys
import time
import traceback
from importlib import resources

from . import __version__
from .errors import RunError, SceneError

EXIT_BAD_INPUT = 2


def _default_scene_text():
    return resources.files("pdem").joinpath("default_scene.toml").read_text()


def _load(args, extra=()):
    """The scene, loaded by every rank of the job together (its particle file scanned by
    the root alone)."""
    from decomposition import world
    from .scene import load_scene
    overrides = list(args.set or []) + list(extra)
    comm = world()[0]
    if getattr(args, "scene", None):
        return load_scene(args.scene, overrides, comm=comm)
    return load_scene(text=_default_scene_text(), overrides=overrides, comm=comm)


def _check_output_path(scene):
    path = scene.output.file
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise SceneError("output.file", path, f"folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise SceneError("output.file", path, f"folder {folder} is not writable")
    if os.path.isdir(path):
        raise SceneError("output.file", path, "is a folder; name a file")


class _Progress:
    """tqdm bar on a terminal; on a log file a line every 10 %."""

    def __init__(self, total):
        self.total, self.t0, self.next_report = total, time.perf_counter(), 0.1
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, unit="step", dynamic_ncols=True, mininterval=0.5)
        self.done = 0

    def __call__(self, done):
        if self.bar is not None:
            self.bar.update(done - self.done)
        elif done >= self.next_report * self.total:
            rate = done / max(time.perf_counter() - self.t0, 1e-9)
            print(f"  step {done}/{self.total}  {rate:,.0f} steps/s", file=sys.stderr, flush=True)
            self.next_report += 0.1
        self.done = done

    def close(self):
        if self.bar is not None:
            self.bar.close()


def _resume_scene(args, extra):
    """The checkpoint and its scene, with the overrides that may change on resume."""
    from .checkpoint import Checkpoint
    if getattr(args, "scene", None):
        raise SceneError("SCENE", args.scene, "--resume takes the scene from the checkpoint; give one or the other")
    checkpoint = Checkpoint(args.resume)
    return checkpoint, _resume_scene_from(checkpoint, list(args.set or []) + extra, args.out is not None)


def _resume_scene_from(checkpoint, overrides, out_given=None):
    """The scene of `checkpoint` with `overrides` (only those that may change on resume)."""
    from .checkpoint import check_resume_scene
    from .scene import load_scene
    original = load_scene(text=checkpoint.scene_text, source_dir=checkpoint.scene_dir)
    extra = []
    if out_given is None:
        out_given = any(item.startswith("output.file=") for item in overrides)
    if not out_given and os.path.abspath(original.output.file) != checkpoint.results_file:
        extra.append(f"output.file={json.dumps(checkpoint.results_file)}")     # the run's own file, from anywhere
    scene = load_scene(text=checkpoint.scene_text, overrides=list(overrides) + extra,
                       source_dir=checkpoint.scene_dir)
    check_resume_scene(original, scene)
    if scene.integration.steps < checkpoint.step:
        raise SceneError("integration.steps", scene.integration.steps,
                         f"is the whole length of the run; the checkpoint is at step {checkpoint.step} already")
    return scene


def cmd_run(args):
    extra = []
    if args.steps is not None:
        extra.append(f"integration.steps={args.steps}")
    if args.out is not None:
        extra.append(f"output.file={json.dumps(args.out)}")
    checkpoint = None
    if args.resume:
        checkpoint, scene = _resume_scene(args, extra)
    else:
        scene = _load(args, extra)
    return run_scene(scene, checkpoint)


def run_scene(scene, checkpoint=None, comm=None, quiet=False):
    """`pdem run` of a loaded scene (from its start or a checkpoint) on this process or
    the ranks of `comm`: results file, checkpoints, signals, the summary lines."""
    from decomposition.groups import size_and_rank
    from .api import Simulation
    from .errors import CheckpointError, OutputError
    _check_output_path(scene)
    n_ranks, rank = size_and_rank(comm)
    if (checkpoint is not None and scene.decomposition.snapshots == "per_rank" and n_ranks != checkpoint.n_ranks):
        raise CheckpointError(f"{checkpoint.path}: per_rank snapshots resume on the rank count that wrote them "
                              f"({checkpoint.n_ranks}); or --set decomposition.snapshots=gathered")
    d = scene.derived
    steps = scene.integration.steps
    start = checkpoint.step if checkpoint is not None else 0
    say = rank == 0 and not quiet
    if say:
        resumed = f", resumed at step {start} from {checkpoint.path}" if checkpoint is not None else ""
        print(f"pdem {__version__}: {d.n_particles} particles on {n_ranks} rank(s), {scene.box.boundary} box "
              f"{' x '.join(f'{v:.4g}' for v in d.box)} m, dt = {d.dt:.4g} s, {steps} steps{resumed}", flush=True)
    if say and scene.advice is not None:
        from .advise import one_line
        print(f"model = auto: {one_line(scene.advice)}", flush=True)
    t_setup = time.perf_counter()
    sim = Simulation(scene, output=True, resume=checkpoint, comm=comm, signals=True)
    engine = sim.engine
    progress = _Progress(steps - start) if (say and steps - start >= 1000) else None
    t_run = time.perf_counter()
    ok = False
    try:
        sim.run(steps - start, progress)
        ok = True
    except OutputError as err:
        newest = engine.checkpointer.last_path or (checkpoint.path if checkpoint is not None else None)
        kept = f"; the newest checkpoint {newest} is intact" if newest and newest not in str(err) else ""
        raise OutputError(f"{err}{kept}", err.collective) from None
    finally:
        if progress:
            progress.close()
        sim.close(success=ok)
    wall = time.perf_counter() - t_run
    last = sim.sample()
    if say:
        done = steps - start
        rate = d.n_particles * done / max(wall, 1e-9)
        print(f"done: {done} steps in {wall:.2f} s ({rate:.3g} particle-steps/s; setup and compilation {t_run - t_setup:.2f} s), "
              f"{engine.nlist.builds} neighbour builds")
        print(f"  strain {last['strain']:.4g}, contacts {int(last['n_contacts'])}, coordination "
              f"{last['coordination']:.3f}, pressure {last['pressure']:.4g} Pa, "
              f"fluctuation KE {last['kinetic_energy']:.4g} J")
        if "thermal_energy" in last:
            residual = last["thermal_energy_residual"]
            ratio = f", q_cond,y / q_ref {last['q_cond'][1] / last['q_ref']:.4g}" if last["q_ref"] else ""
            print(f"  mean temperature {last['mean_temperature']:.6g} K{ratio}, to the fluid "
                  f"{last['q_trans']:.4g} W, energy budget residual {residual:.3g} J")
            if "q_rad" in last and last["q_ref"]:
                print(f"  radiation: q_rad,y / q_ref {last['q_rad'][1] / last['q_ref']:.4g}, "
                      f"{last['radiation_escaping']:.3g} of the emission escapes the cutoff")
        print(f"  wrote {os.path.abspath(scene.output.file)} and {os.path.splitext(scene.output.file)[0]}.xdmf")
    return 0


def cmd_validate(args):
    from .derive import check_start_file
    scene = _load(args)
    check_start_file(scene)        # what a run checks on its slabs at the start, on the whole file
    d = scene.derived
    print(f"{args.scene}: ok ({d.n_particles} particles, {scene.box.boundary}, dt = {d.dt:.4g} s)")
    return 0


def cmd_info(args):
    from .derive import info_dict
    scene = _load(args)
    info = info_dict(scene)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(scene.toml_text())
    print("# derived")
    for key, value in info.items():
        if key != "groups":
            print(f"{key:>16} = {value}")
    print("# dimensionless groups")
    for key, value in info["groups"].items():
        print(f"{key:>16} = {value}")
    from .advise import advise, one_line
    print("# " + one_line(scene.advice or advise(scene)))
    return 0


def cmd_sweep(args):
    from decomposition import world
    from .sweep import default_out, load_sweep, run_local, run_packed, run_point, write_slurm, write_table
    out = os.path.abspath(args.out or default_out(args.sweep))
    sweep = load_sweep(args.sweep, out)          # every point validated before anything runs
    comm, size, rank = world()
    if rank == 0:
        parent = os.path.dirname(out)
        if not os.path.isdir(parent):
            raise SceneError("--out", args.out, f"folder {parent} does not exist")
        os.makedirs(out, exist_ok=True)
    if args.slurm:
        script = write_slurm(sweep, out, args.time)
        print(f"pdem sweep: {len(sweep.points)} points; wrote {script} (submit with: sbatch {script})")
        return 0
    if args.table_only:
        csv_path, h5_path, rows = write_table(sweep, out)
        print(f"pdem sweep: wrote {csv_path} and {h5_path} ({len(rows)} rows)")
        return 0
    if args.point is not None:         # one point on all of this job's ranks (a SLURM array task)
        if not 0 <= args.point < len(sweep.points):
            raise SceneError("--point", args.point, f"the sweep has points 0..{len(sweep.points) - 1}")
        if rank == 0:
            os.makedirs(os.path.join(out, "points"), exist_ok=True)
        run_point(sweep, sweep.points[args.point], out, comm)
        failed, stopped = [], False
    elif size > 1:
        failed, stopped = run_packed(sweep, out, comm)
    else:
        failed, stopped = run_local(sweep, out, max(1, args.jobs))
    if rank == 0:
        csv_path, h5_path, rows = write_table(sweep, out)
        done = sum(1 for r in rows if r["status"].startswith("done"))
        print(f"pdem sweep: {done} of {len(rows)} points done; wrote {csv_path} and {h5_path}")
        if failed:
            names = ", ".join(f"{p.name} ({p.label})" for p in failed)
            print(f"pdem: sweep: {len(failed)} point(s) failed: {names}; see {out}/points/<point>.log",
                  file=sys.stderr)
    if stopped:
        return 75
    return EXIT_RUN_ERROR if failed else 0


def cmd_average(args):
    from .results import open_results
    res = open_results(args.results)
    names = args.quantity or None
    averages = res.averages(names, args.start_step)
    if args.json:
        print(json.dumps({k: v.as_dict() for k, v in averages.items()}, indent=2))
        return 0
    print(f"{args.results}: {len(res.series['step'])} samples, steps 0..{int(res.series['step'][-1])}; "
          "steady state from MSER-5, errors from batch means")
    print(f"{'quantity':>22} {'start step':>10} {'mean':>14} {'std. error':>12} {'n_indep':>8}  steady")
    for name, a in averages.items():
        print(f"{name:>22} {a.start_step:>10d} {a.mean:>14.6g} {a.error:>12.3g} {a.n_independent:>8.1f}  "
              f"{'yes' if a.steady else 'NO (run longer)'}")
    return 0


def cmd_plot(args):
    from . import plot
    if args.source.endswith((".csv",)) or args.x or args.y:
        if not (args.x and args.y):
            raise SceneError("--x/--y", None, "a table plot needs --x COLUMN and --y COLUMN")
        out = args.o or os.path.splitext(args.source)[0] + f"_{args.y}_vs_{args.x}.png"
        fits = plot.plot_table(args.source, args.x, args.y, out, by=args.by, logx=args.logx, logy=args.logy,
                               fit=args.fit, where=args.where, fit_range=args.fit_range)
        for label, fit in fits.items():
            print(f"{label}: {args.y} ~ {fit['prefactor']:.4g} {args.x}^{fit['exponent']:.4g} "
                  f"(95 % interval of the exponent {fit['low']:.4g} .. {fit['high']:.4g}, {fit['n']} points)")
        print(f"wrote {out}")
        return 0
    out = args.o or os.path.splitext(args.source)[0] + "_plots"
    for path in plot.plot_results(args.source, out):
        print(f"wrote {path}")
    return 0


def cmd_advise(args):
    from .advise import advise, one_line
    scene = _load(args)
    advice = scene.advice if scene.advice is not None and args.tolerance is None else advise(
        scene, tolerance=args.tolerance if args.tolerance is not None else 0.01)
    if args.json:
        print(json.dumps(advice, indent=2, default=float))
        return 0
    print(one_line(advice))
    for name in ("thermal", "radiation"):
        part = advice[name]
        print(f"  {name}: {part['model']}: {part['reason']}")
        if part["expected_error"]:
            errors = ", ".join(f"{k} {v:.2g}" for k, v in part["expected_error"].items())
            print(f"    expected error: {errors}; cost {part['relative_cost']:.3g}x DEM alone")
    for warning in advice["warnings"]:
        print(f"  warning: {warning}")
    return 0


def build_parser():
    parser = argparse.ArgumentParser(prog="pdem", description="Discrete element simulation of granular flows.")
    parser.add_argument("--version", action="version", version=f"pdem {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    set_help = "override a scene key, value parsed as TOML, e.g. --set contact.friction=0.3"
    run = sub.add_parser("run", help="run a scene (the embedded default scene without SCENE)")
    run.add_argument("scene", nargs="?", help="scene file (TOML)")
    run.add_argument("--steps", type=int, help="number of steps (integration.steps)")
    run.add_argument("--out", help="results file (output.file)")
    run.add_argument("--resume", metavar="CHECKPOINT",
                     help="continue the run of a checkpoint (<results>.ckpt-<step>.h5); --steps is the total length")
    run.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help=set_help)
    run.set_defaults(func=cmd_run)
    val = sub.add_parser("validate", help="check a scene file")
    val.add_argument("scene")
    val.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help=set_help)
    val.set_defaults(func=cmd_validate)
    info = sub.add_parser("info", help="print a scene with its derived quantities and groups")
    info.add_argument("scene", nargs="?")
    info.add_argument("--json", action="store_true", help="one JSON object")
    info.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help=set_help)
    info.set_defaults(func=cmd_info)
    adv = sub.add_parser("advise", help="which thermal and radiation models a scene needs, from measurements")
    adv.add_argument("scene", nargs="?")
    adv.add_argument("--tolerance", type=float, help="relative error allowed (default 0.01, or the scene's)")
    adv.add_argument("--json", action="store_true", help="one JSON object")
    adv.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help=set_help)
    adv.set_defaults(func=cmd_advise)
    sweep = sub.add_parser("sweep", help="run a sweep over scene keys and tabulate steady-state averages")
    sweep.add_argument("sweep", help="sweep file (TOML): scene, [set], [axes], zip, ranks")
    sweep.add_argument("--jobs", type=int, default=1, help="points run at once on this machine (default 1)")
    sweep.add_argument("--out", help="results folder (default: beside the sweep file, named after it)")
    sweep.add_argument("--slurm", action="store_true", help="write DIR/sweep.slurm, an array job, and run nothing")
    sweep.add_argument("--time", default="24:00:00", help="--slurm: time limit per array task")
    sweep.add_argument("--point", type=int, help="run only this point (an array task)")
    sweep.add_argument("--table-only", action="store_true", help="only rebuild DIR/table.csv and table.h5")
    sweep.set_defaults(func=cmd_sweep)
    avg = sub.add_parser("average", help="steady-state averages with standard errors of a results file")
    avg.add_argument("results")
    avg.add_argument("--json", action="store_true", help="one JSON object")
    avg.add_argument("--quantity", action="append", help="only this quantity (repeatable; any scalar series)")
    avg.add_argument("--start-step", type=int, help="average from this step instead of the detected start")
    avg.set_defaults(func=cmd_average)
    plt = sub.add_parser("plot", help="figures of a results file, or of a sweep table (needs the plot extra)")
    plt.add_argument("source", help="RESULTS.h5, or TABLE.csv / table.h5 with --x and --y")
    plt.add_argument("-o", help="output folder (results) or PNG file (table)")
    plt.add_argument("--x", help="table column on the x axis")
    plt.add_argument("--y", help="table column on the y axis (its _err column gives the error bars)")
    plt.add_argument("--by", help="one curve per value of this column")
    plt.add_argument("--logx", action="store_true")
    plt.add_argument("--logy", action="store_true")
    plt.add_argument("--fit", choices=("power",), help="fit y = a x^b per curve; b and its 95 % interval")
    plt.add_argument("--fit-range", nargs=2, type=float, metavar=("LO", "HI"), help="fit only LO <= x <= HI")
    plt.add_argument("--where", action="append", metavar="COLUMN=VALUE", help="only these rows (repeatable)")
    plt.set_defaults(func=cmd_plot)
    return parser


EXIT_RUN_ERROR = 1        # the run stopped: RunError, the health guard (partial results kept)
EXIT_OUTPUT_ERROR = 74    # EX_IOERR: the output folder became unwritable or full


def _stop(message, collective, code):
    """One line, printed once: by the root when every rank stopped alike, else by the
    failing rank, which then ends the whole job (nothing waits in a collective)."""
    from decomposition import abort_job, world
    _, size, rank = world()
    if collective:
        if rank == 0:
            print(f"pdem: {message}", file=sys.stderr, flush=True)
        return code
    where = f" (rank {rank})" if size > 1 else ""
    print(f"pdem: {message}{where}", file=sys.stderr, flush=True)
    if size > 1:
        abort_job(code)
    return code


def main(argv=None):
    args = build_parser().parse_args(argv)
    from decomposition import UnsupportedRankCount
    from .checkpoint import EXIT_STOPPED, Stopped
    from .errors import CheckpointError, OutputError
    try:
        return args.func(args)
    except (SceneError, CheckpointError) as err:     # every rank reads the same input and stops alike
        return _stop(str(err), True, EXIT_BAD_INPUT)
    except UnsupportedRankCount as err:
        if err.rank == 0:       # every rank stops on its own: nothing waits, nothing hangs
            print(f"pdem: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Stopped as err:
        return _stop(str(err), True, EXIT_STOPPED)
    except RunError as err:
        return _stop(f"{err}; partial results kept in <output.file>.partial", err.collective, EXIT_RUN_ERROR)
    except OutputError as err:
        return _stop(str(err), err.collective, EXIT_OUTPUT_ERROR)
    except KeyboardInterrupt:
        print("pdem: interrupted", file=sys.stderr)
        return 130
    except Exception:
        from decomposition import abort_job, world
        _, size, rank = world()
        if size > 1:   # one rank failed: end the whole job with its message, never hang
            print(f"pdem: rank {rank} failed:\n{traceback.format_exc()}", file=sys.stderr, flush=True)
            abort_job(1)
        raise


if __name__ == "__main__":
    sys.exit(main())
