"""Checkpoints: the declared run state at a step boundary, in one HDF5 file
`<results file>.ckpt-<step>.h5`, and the resume from one.

A checkpoint is taken right after a neighbour rebuild (the checkpoint forces one):
then every layout-bound array (neighbour list, pair images, ghosts, radiation pair
rows) is a function of the declared state alone, and a resumed run rebuilds the very
same layout. That makes the continuation bit for bit on the same rank count, since a
run checkpointing at the same steps rebuilds at the same steps too.

Gathered, not parallel: every rank streams its declarations to the root, one array at
a time, and the root writes each into its place in one file (h5py from PyPI has no
MPI-IO; one file is readable on any rank count and is renamed into place atomically as
a whole); the root holds one array of another rank at a time. Rows are stored in rank order with
their rank, so the same rank count reads back only its own rows, in their order;
another rank count reads its particles by slab and its pair rows by id, in chunks.

Written atomically: `<name>.tmp`, flush, fsync, rename, fsync of the folder; the
older ones are pruned only after the new one is in place, so a kill -9 at any moment
leaves every earlier checkpoint complete.
"""
import glob
import os
import re
import signal
import time

import h5py
import numpy as np

from . import faults
from .errors import CheckpointError, OutputError
from .ids import has_end_among, split_pair_key
from .particles import ParticleState

FORMAT = "pdem-checkpoint"
FORMAT_VERSION = 1
# what may differ on resume: how long the run is and where and how often it writes
RESUME_MAY_CHANGE = ("integration.steps", "output.*", "checkpoint.*")
STOP_SIGNALS = (signal.SIGTERM, signal.SIGUSR1)
EXIT_STOPPED = 75         # EX_TEMPFAIL: stopped on a signal after writing a checkpoint; resume it


class Stopped(Exception):
    """A signal asked the run to stop: the checkpoint is written, the run ends."""

    def __init__(self, signum, path, step):
        self.signum, self.path, self.step = signum, path, step
        name = signal.Signals(signum).name if signum else "a signal"
        super().__init__(f"stopped by {name} at step {step}; checkpoint {path}; "
                         f"resume with: pdem run --resume {path}")


def checkpoint_path(results_path, step):
    return f"{os.path.abspath(results_path)}.ckpt-{step}.h5"


def list_checkpoints(results_path):
    """[(step, path)] of the finished checkpoints of a results file, oldest first."""
    base = os.path.abspath(results_path)
    pattern = re.compile(re.escape(base) + r"\.ckpt-(\d+)\.h5$")
    found = []
    for path in glob.glob(glob.escape(base) + ".ckpt-*.h5"):
        match = pattern.match(path)
        if match:
            found.append((int(match.group(1)), path))
    return sorted(found)


class Checkpointer:
    """When to write: every `interval` steps, every `wall_interval` minutes (the root's
    clock, agreed in the step's reduction), and once on SIGTERM/SIGUSR1 before stopping."""

    def __init__(self, scene, domain):
        c = scene.checkpoint
        self.interval, self.wall_seconds, self.keep = c.interval, 60.0 * c.wall_interval, c.keep
        self.results = os.path.abspath(scene.output.file)
        self.scene_text, self.scene_dir = scene.toml_text(), scene.source_dir
        self.domain = domain
        self.last_wall = time.monotonic()
        self.stop_signal = 0
        self.last_path = None
        self.pruned_future = False

    def install_signal_handlers(self):
        for signum in STOP_SIGNALS:
            signal.signal(signum, self._on_signal)

    def _on_signal(self, signum, frame):
        self.stop_signal = signum        # acted on at the next step boundary, on every rank

    def requests(self):
        """(checkpoint wanted, stop wanted) of this rank, for the step's reduction."""
        wall = (self.wall_seconds > 0.0 and self.domain.is_root
                and time.monotonic() - self.last_wall >= self.wall_seconds)
        return float(wall), float(self.stop_signal)

    def due(self, sim):
        """Whether the step just done ends with a checkpoint (a cheap test every step)."""
        wanted, stop = sim.requested
        return bool(wanted or stop or (self.interval and sim.step_count % self.interval == 0))

    def write_due(self, sim, writer):
        """The due checkpoint; after a stop request, the end of the run (Stopped)."""
        self.write(sim, writer)
        stop = sim.requested[1]
        if stop:
            raise Stopped(stop, self.last_path, sim.step_count)

    def write(self, sim, writer):
        """Collective: every rank rebuilds and streams its declarations to the root, one
        array at a time (domain.stream_to_root: the root holds one array of another rank
        at a time, not the whole state); the root makes the file's layout, then writes
        each into its place. A failure to write (a full disk) is every rank's, after the
        stream has drained."""
        sim.rebuild()
        declared = sim.declarations()
        st = sim.state
        n = st.n_owned
        arrays, places = [], []                  # each array and where it goes in the file
        for name in ParticleState.FIELDS:
            arrays.append(getattr(st, name)[:n])
            places.append(f"particles/{name}")
        for model, d in declared.items():
            for name, values in d.fields.items():
                arrays.append(np.asarray(values))
                places.append(f"fields/{model}/{name}")
            for name, (keys, values) in d.pairs.items():
                arrays += [np.asarray(keys, dtype=np.int64), np.asarray(values)]
                places += [f"pairs/{model}/{name}/key", f"pairs/{model}/{name}/value"]
        accumulators = sim.domain.gather_objects({model: d.accumulators for model, d in declared.items()})
        scalars = {model: d.scalars for model, d in declared.items()}
        path = checkpoint_path(self.results, sim.step_count)
        opened = []                               # the root's file, once its layout is made

        def open_file(starts, shapes):
            faults.check_disk()
            series = writer.series_so_far() if writer is not None else {}
            opened.append(_CheckpointFile(path, self, arrays, places, starts, shapes, accumulators, scalars,
                                          series, sim))

        failure = None
        try:
            sim.domain.stream_to_root(arrays, lambda k, first, array: opened[0].put(k, first, array), open_file)
            if opened:
                opened[0].finish()
                self._prune(sim.step_count)
        except OSError as err:
            failure = f"cannot write checkpoint {path}: {err}"
        finally:
            if opened:
                opened[0].discard()
        failure = sim.domain.broadcast(failure)
        if failure:
            previous = f"; the last checkpoint {self.last_path} is intact" if self.last_path else ""
            raise OutputError(failure + previous, collective=True)
        self.last_path = path
        self.last_wall = time.monotonic()

    def _prune(self, step):
        """Keep the newest `keep`; checkpoints beyond this step belong to a run this one
        was resumed from before they were written: they are removed at the first write."""
        found = list_checkpoints(self.results)
        older = [p for s, p in found if s <= step]
        stale = [p for s, p in found if s > step] if not self.pruned_future else []
        self.pruned_future = True
        for path in older[:-self.keep] + stale:
            os.remove(path)


class _CheckpointFile:
    """The root's checkpoint being written: `<path>.tmp` with every dataset made at its
    full size (rows in rank order, with their rank), filled array by array as the ranks'
    arrive (put), then marked complete, flushed, fsynced and renamed into place
    (finish); discard removes a file that was not finished."""

    def __init__(self, path, checkpointer, arrays, places, starts, shapes, accumulators, scalars, series, sim):
        self.path, self.tmp, self.done = path, path + ".tmp", False
        self.file = h5py.File(self.tmp, "w")
        try:
            self._layout(checkpointer, arrays, places, starts, shapes, accumulators, scalars, series, sim)
        except BaseException:
            self.discard()
            raise

    def _layout(self, checkpointer, arrays, places, starts, shapes, accumulators, scalars, series, sim):
        """starts, shapes: domain.stream_to_root's (each rank's first row, the joined shapes)."""
        from . import __version__
        f = self.file
        f.attrs.update({"format": FORMAT, "format_version": FORMAT_VERSION, "pdem_version": __version__,
                        "scene": checkpointer.scene_text, "scene_dir": checkpointer.scene_dir,
                        "results_file": checkpointer.results, "n_ranks": len(starts) - 1, "step": sim.step_count,
                        "time": sim.time, "n_particles": sim.n_global})
        self.datasets = []
        for k, (place, array, shape) in enumerate(zip(places, arrays, shapes)):
            self.datasets.append(f.create_dataset(place, shape=shape, dtype=array.dtype))
            if place == "particles/ids" or place.endswith("/key"):       # each row's rank beside them
                group = place.rsplit("/", 1)[0]
                ranks = f.create_dataset(group + "/rank", shape=shape[:1], dtype=np.int32)
                for r in range(len(starts) - 1):
                    if starts[r + 1, k] > starts[r, k]:
                        ranks[starts[r, k]:starts[r + 1, k]] = r
                f[group].attrs["rank_starts"] = starts[:, k]     # where each rank's rows begin
        for model in accumulators[0]:
            group = f.require_group(f"accumulators/{model}")
            for name in accumulators[0][model]:
                group[name] = np.stack([np.asarray(part[model][name], dtype=np.float64) for part in accumulators])
            group = f.require_group(f"scalars/{model}")
            for name, value in scalars[model].items():
                group.attrs[name] = value
        group = f.create_group("series")
        for name, values in series.items():
            group[name] = values

    def put(self, k, first, array):
        if len(array):
            self.datasets[k][first:first + len(array)] = array

    def finish(self):
        self.file.attrs["complete"] = True           # last: a file without it was cut short
        self.file.close()
        with open(self.tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(self.tmp, self.path)
        self.done = True
        folder = os.open(os.path.dirname(self.path), os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)

    def discard(self):
        if not self.done:
            try:
                self.file.close()
            finally:
                if os.path.exists(self.tmp):
                    os.remove(self.tmp)


class Checkpoint:
    """A checkpoint, read per rank: the small parts (attributes, series, scalars,
    accumulators) when opened, each rank's rows only when asked (particles, fields,
    pairs): on the rank count that wrote it its own contiguous rows, on another its slab
    (positions) and the pair rows with an end among its particles, scanned in chunks of
    pdem.particles.CHUNK_ROWS rows, so no rank holds the whole state."""

    def __init__(self, path):
        self.path = os.path.abspath(path)
        try:
            with h5py.File(self.path, "r") as f:
                attrs = dict(f.attrs)
                if attrs.get("format") != FORMAT:
                    raise CheckpointError(f"{path}: not a pdem checkpoint")
                if attrs.get("format_version") != FORMAT_VERSION:
                    raise CheckpointError(f"{path}: checkpoint format version {attrs.get('format_version')}, this "
                                          f"pdem reads version {FORMAT_VERSION}; resume it with the pdem that wrote it")
                if not attrs.get("complete"):
                    raise CheckpointError(f"{path}: incomplete checkpoint (cut short while written)")
                f.visititems(_read_last_row)        # a file cut short fails here, not in the run
                self.series = _read_group(f["series"]) if "series" in f else {}
                self.scalar_attrs = {model: dict(group.attrs) for model, group in f["scalars"].items()}
                self.stacked = _read_group(f["accumulators"]) if "accumulators" in f else {}
        except CheckpointError:
            raise
        except (OSError, KeyError, ValueError, TypeError) as err:
            raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({err})") from None
        self.scene_text, self.scene_dir = str(attrs["scene"]), str(attrs["scene_dir"])
        self.results_file = str(attrs["results_file"])
        self.n_ranks, self.step, self.time = int(attrs["n_ranks"]), int(attrs["step"]), float(attrs["time"])
        self.n_particles = int(attrs["n_particles"])
        self._rows = None

    def particles(self, domain):
        """This rank's particles: its own rows, in their order, on the same rank count;
        by slab otherwise."""
        with h5py.File(self.path, "r") as f:
            p = f["particles"]
            if domain.size == self.n_ranks:
                self._rows = _rank_rows(p, domain.rank)
            else:
                self._rows = _chunks_where(p["x"], domain.owns)
            return ParticleState.from_fields({name: _take(p[name], self._rows) for name in ParticleState.FIELDS})

    def fields(self):
        with h5py.File(self.path, "r") as f:
            return {(model, name): _take(values, self._rows)
                    for model, group in (f["fields"].items() if "fields" in f else ())
                    for name, values in group.items()}

    def pairs(self, state, domain):
        """Each table's rows for this rank: its own on the same rank count; otherwise
        every row with an end among its particles (both ranks of a split pair get it)."""
        out = {}
        ids = np.sort(state.ids[:state.n_owned])
        with h5py.File(self.path, "r") as f:
            for model, tables in (f["pairs"].items() if "pairs" in f else ()):
                for name, table in tables.items():
                    if domain.size == self.n_ranks:
                        rows = _rank_rows(table, domain.rank)
                    else:
                        rows = _chunks_where(table["key"], lambda keys: has_end_among(*split_pair_key(keys), ids))
                    out[(model, name)] = (_take(table["key"], rows), _take(table["value"], rows))
        return out

    def scalars(self, model):
        return self.scalar_attrs.get(model, {})

    def accumulators(self, model, domain):
        """This rank's share: its own on the same rank count; otherwise the sums over
        the old ranks on the root and zeros elsewhere (they are additive)."""
        out = {}
        for name, stacked in self.stacked.get(model, {}).items():
            if domain.size == self.n_ranks:
                value = stacked[domain.rank]
            else:
                value = stacked.sum(axis=0) if domain.rank == 0 else np.zeros_like(stacked[0])
            out[name] = value if np.ndim(value) else float(value)
        return out


def _read_last_row(name, item):
    if isinstance(item, h5py.Dataset) and item.shape and item.shape[0]:
        item[item.shape[0] - 1]


def _read_group(group):
    return {k: (_read_group(v) if isinstance(v, h5py.Group) else v[()]) for k, v in group.items()}


def _chunk_starts(n):
    from .particles import CHUNK_ROWS
    return range(0, n, CHUNK_ROWS), CHUNK_ROWS


def _rank_rows(group, rank):
    """slice of the rows of `rank` in a group of datasets stored in rank order: from its
    rank_starts attribute, or found in its rank column chunk by chunk (a file without)."""
    if "rank_starts" in group.attrs:
        starts = group.attrs["rank_starts"]
        return slice(int(starts[rank]), int(starts[rank + 1]))
    ranks = group["rank"]
    starts, size = _chunk_starts(ranks.shape[0])
    first = stop = None
    for a in starts:
        chunk = ranks[a:a + size]
        hit = np.nonzero(chunk == rank)[0]
        if len(hit):
            first = a + int(hit[0]) if first is None else first
            stop = a + int(hit[-1]) + 1
        elif first is not None:
            break
    return slice(0, 0) if first is None else slice(first, stop)


def _chunks_where(dataset, select):
    """[(first row, rows of the chunk where select(chunk) holds)] over the dataset."""
    starts, size = _chunk_starts(dataset.shape[0])
    return [(a, np.nonzero(select(dataset[a:a + size]))[0]) for a in starts]


def _take(dataset, rows):
    """The rows of a dataset: a slice, or the chunks' rows of _chunks_where."""
    if isinstance(rows, slice):
        return dataset[rows]
    _, size = _chunk_starts(dataset.shape[0])
    parts = [dataset[a:a + size][hit] for a, hit in rows if len(hit)]
    return np.concatenate(parts) if parts else np.zeros((0,) + dataset.shape[1:], dtype=dataset.dtype)


def check_resume_scene(original, resumed):
    """Refuse overrides that change the physics (one line naming the first such key)."""
    for section, values in original.sections.items():
        for key, value in vars(values).items():
            if section in ("output", "checkpoint") or f"{section}.{key}" == "integration.steps":
                continue
            new = getattr(resumed.sections[section], key)
            if new != value:
                raise CheckpointError(f"{section}.{key} = {new!r} differs from the checkpoint's {value!r}: on resume "
                                      f"only {', '.join(RESUME_MAY_CHANGE)} may change")
