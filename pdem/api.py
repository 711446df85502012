"""The Python interface: what `pdem run` does, one call at a time.

    import pdem
    scene = pdem.load_scene("jobs/scenes/sheared_box.toml", overrides={"integration.steps": 2000})
    sim = pdem.Simulation(scene)              # serial, or on the ranks of mpiexec
    sim.run(1000)
    sim.particles.T, sim.sample()["pressure"]
    sim.close()
    res = pdem.open_results("sheared_box.h5")   # with output=True
"""
import json
import os
import time
from types import SimpleNamespace

import numpy as np

from . import __version__
from .results import open_results  # noqa: F401  (re-exported)


def _override_text(key, value):
    """`section.key=value` with the value as TOML (json spells numbers, bools, strings and
    lists the way TOML reads them)."""
    if isinstance(value, (np.generic,)):
        value = value.item()
    return f"{key}={json.dumps(value)}"


def load_scene(path_or_text=None, overrides=None, source_dir=None):
    """A validated scene from a file path or TOML text (None: the embedded default scene).
    overrides: {"section.key": value} or ["section.key=TOML value", ...]."""
    from .scene import load_scene as _load
    items = []
    if isinstance(overrides, dict):
        items = [_override_text(k, v) for k, v in overrides.items()]
    elif overrides:
        items = list(overrides)
    if path_or_text is None:
        from importlib import resources
        text = resources.files("pdem").joinpath("default_scene.toml").read_text()
        return _load(text=text, overrides=items, source_dir=source_dir)
    text = str(path_or_text)
    if "\n" in text or "=" in text and not os.path.exists(text):
        return _load(text=text, overrides=items, source_dir=source_dir)
    return _load(os.fspath(path_or_text), items)


class Simulation:
    """A run of `scene` on this process (serial) or on the ranks of `comm` (default: the
    ranks of mpiexec, if it started this process).

    output: None keeps the series in memory only; True writes scene.output.file (or give
    a path) with snapshots and checkpoints as the scene says, renamed into place by
    close(). resume: a checkpoint path (or checkpoint.Checkpoint) to continue from
    (output then defaults to True)."""

    def __init__(self, scene, output=None, resume=None, comm=None, signals=False):
        from decomposition import make_domain
        from .checkpoint import Checkpoint, Checkpointer
        from .output import RankSnapshots, ResultsWriter
        from .simulation import Simulation as Engine
        if isinstance(resume, (str, os.PathLike)):
            resume = Checkpoint(os.fspath(resume))
        if resume is not None and output is None:
            output = True
        if isinstance(output, (str, os.PathLike)):
            scene = _with_output(scene, os.fspath(output))
        self.scene, self.checkpoint = scene, resume
        self.domain = make_domain(scene, comm)
        self.t_setup = time.perf_counter()
        self.engine = Engine(scene, self.domain, checkpoint=resume)
        self.writer = None
        self.memory = None
        self.path = None
        engine, domain = self.engine, self.domain
        if output:
            self.path = os.path.abspath(scene.output.file)
            if domain.is_root:
                self.writer = ResultsWriter(scene.output.file, scene.toml_text(), __version__, domain.size,
                                            resume=resume)
                self.writer.file.attrs["scene_dir"] = scene.source_dir
                if scene.advice is not None:      # model = "auto": what it chose and why
                    self.writer.file.attrs["advice"] = json.dumps(scene.advice, default=float)
                if engine.thermal is not None:
                    self.writer.add_group("thermal", {"shell_radii": engine.thermal.shell_radii()})
                    self.writer.xdmf_scalars = ("T_surface", "T_vol")
            if scene.decomposition.snapshots == "per_rank":
                start = resume.step if resume is not None else None
                engine.rank_snapshots = RankSnapshots(scene.output.file, domain.rank, resume_step=start)
            engine.checkpointer = Checkpointer(scene, domain)
            if signals:
                engine.checkpointer.install_signal_handlers()
        else:
            self.memory = _MemorySeries()
        self.last_sample = None
        self.closed = False
        self.t_run = None

    @property
    def _sink(self):
        # in memory every rank keeps the (reduced, hence equal) rows: sample() then needs no
        # collective on one rank that another skips
        return self.writer if self.writer is not None else self.memory

    def run(self, steps, progress=None):
        """Advance `steps` DEM steps (collective: every rank calls it)."""
        engine = self.engine
        if self.t_run is None:
            self.t_run = time.perf_counter()
        engine.run(int(steps), self._sink, progress, record=True)
        self.last_sample = None

    @property
    def step(self):
        return self.engine.step_count

    @property
    def time(self):
        return self.engine.time

    @property
    def particles(self):
        """The owned particles (read-only copies): ids, x (wrapped into the box), v, radius,
        and T (volume-mean temperature) with a thermal model."""
        engine = self.engine
        ids, x, v, _, radius = engine.wrapped_owned()
        fields = {"ids": ids.copy(), "x": x, "v": v, "radius": radius.copy()}
        if engine.thermal is not None:
            from thermal.model import volume_mean
            fields["T"] = np.array(volume_mean(engine.thermal.T_shells, engine.state.n_owned))
        for value in fields.values():
            value.flags.writeable = False
        return SimpleNamespace(**fields)

    def sample(self):
        """The latest series sample (name -> value) at the current step (collective)."""
        rows = self.memory.rows if self.memory is not None else None
        if rows and rows[-1]["step"] == self.engine.step_count:
            return rows[-1]
        if self.last_sample is None or self.last_sample["step"] != self.engine.step_count:
            self.last_sample = self.engine.sample()
        return self.last_sample

    @property
    def series(self):
        """The series recorded so far: in memory on every rank, or read back from the results
        file on the root."""
        if self.memory is not None:
            return self.memory.series_so_far()
        return self.writer.series_so_far() if self.writer is not None else {}

    def close(self, success=True):
        """Flush, write the timings and rename the results into place (success) or keep
        them as .partial."""
        if self.closed:
            return
        self.closed = True
        engine = self.engine
        if engine.rank_snapshots is not None:
            engine.rank_snapshots.close(success=success)
        if self.writer is not None:
            wall = time.perf_counter() - (self.t_run or time.perf_counter())
            self.writer.add_group("run", {}, {"wall_seconds": wall,
                                              **{f"seconds_{k}": v for k, v in engine.timers.items()}})
            self.writer.close(success=success)
        if success:
            self.domain.close()

    def __enter__(self):
        return self

    def __exit__(self, kind, value, tb):
        self.close(success=kind is None)
        return False


class _MemorySeries:
    """The series kept in memory (output=None), on every rank; snapshots are not kept."""

    keeps_snapshots = False

    def __init__(self):
        self.rows = []

    def append_series(self, row):
        self.rows.append(row)

    def series_so_far(self):
        if not self.rows:
            return {}
        return {key: np.asarray([row[key] for row in self.rows]) for key in self.rows[0]}


def _with_output(scene, path):
    from .scene import load_scene as _load
    return _load(text=scene.toml_text(), overrides=[f"output.file={json.dumps(path)}"], source_dir=scene.source_dir)
