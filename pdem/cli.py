"""The `pdem` command: run, validate, info."""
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
    from .scene import load_scene
    overrides = list(args.set or []) + list(extra)
    if getattr(args, "scene", None):
        return load_scene(args.scene, overrides)
    return load_scene(text=_default_scene_text(), overrides=overrides)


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
    from .checkpoint import Checkpoint, check_resume_scene
    from .scene import load_scene
    if getattr(args, "scene", None):
        raise SceneError("SCENE", args.scene, "--resume takes the scene from the checkpoint; give one or the other")
    checkpoint = Checkpoint(args.resume)
    original = load_scene(text=checkpoint.scene_text, source_dir=checkpoint.scene_dir)
    if args.out is None and os.path.abspath(original.output.file) != checkpoint.results_file:
        extra.append(f"output.file={json.dumps(checkpoint.results_file)}")     # the run's own file, from anywhere
    scene = load_scene(text=checkpoint.scene_text, overrides=list(args.set or []) + extra,
                       source_dir=checkpoint.scene_dir)
    check_resume_scene(original, scene)
    if scene.integration.steps < checkpoint.step:
        raise SceneError("integration.steps", scene.integration.steps,
                         f"is the whole length of the run; the checkpoint is at step {checkpoint.step} already")
    return checkpoint, scene


def cmd_run(args):
    from decomposition import make_domain
    from .checkpoint import Checkpointer
    from .errors import CheckpointError, OutputError
    from .output import RankSnapshots, ResultsWriter
    from .simulation import Simulation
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
    _check_output_path(scene)
    domain = make_domain(scene)
    per_rank = scene.decomposition.snapshots == "per_rank"
    if checkpoint is not None and per_rank and domain.size != checkpoint.n_ranks:
        raise CheckpointError(f"{checkpoint.path}: per_rank snapshots resume on the rank count that wrote them "
                              f"({checkpoint.n_ranks}); or --set decomposition.snapshots=gathered")
    d = scene.derived
    steps = scene.integration.steps
    start = checkpoint.step if checkpoint is not None else 0
    if domain.is_root:
        resumed = f", resumed at step {start} from {checkpoint.path}" if checkpoint is not None else ""
        print(f"pdem {__version__}: {d.n_particles} particles on {domain.size} rank(s), {scene.box.boundary} box "
              f"{' x '.join(f'{v:.4g}' for v in d.box)} m, dt = {d.dt:.4g} s, {steps} steps{resumed}", flush=True)
    t_setup = time.perf_counter()
    sim = Simulation(scene, domain, checkpoint=checkpoint)
    writer = (ResultsWriter(scene.output.file, scene.toml_text(), __version__, domain.size, resume=checkpoint)
              if domain.is_root else None)
    if writer is not None and sim.thermal is not None:
        writer.add_group("thermal", {"shell_radii": sim.thermal.shell_radii()})
        writer.xdmf_scalars = ("T_surface", "T_vol")
    if per_rank:
        sim.rank_snapshots = RankSnapshots(scene.output.file, domain.rank, resume_step=start if checkpoint else None)
    sim.checkpointer = Checkpointer(scene, domain)
    sim.checkpointer.install_signal_handlers()
    if checkpoint is None:
        sim.write_initial(writer)
    progress = _Progress(steps - start) if (domain.is_root and steps - start >= 1000) else None
    t_run = time.perf_counter()
    ok = False
    try:
        sim.run(steps - start, writer, progress, record=True)
        ok = True
    except OutputError as err:
        newest = sim.checkpointer.last_path or (checkpoint.path if checkpoint is not None else None)
        kept = f"; the newest checkpoint {newest} is intact" if newest and newest not in str(err) else ""
        raise OutputError(f"{err}{kept}", err.collective) from None
    finally:
        if progress:
            progress.close()
        if sim.rank_snapshots is not None:
            sim.rank_snapshots.close(success=ok)
        if writer is not None:
            writer.add_group("run", {}, {"wall_seconds": time.perf_counter() - t_run,
                                         **{f"seconds_{k}": v for k, v in sim.timers.items()}})
            writer.close(success=ok)
    wall = time.perf_counter() - t_run
    last = sim.sample()
    if domain.is_root:
        done = steps - start
        rate = d.n_particles * done / max(wall, 1e-9)
        print(f"done: {done} steps in {wall:.2f} s ({rate:.3g} particle-steps/s; setup and compilation {t_run - t_setup:.2f} s), "
              f"{sim.nlist.builds} neighbour builds")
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
    scene = _load(args)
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
