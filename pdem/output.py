"""HDF5 results (h5py) and the XDMF file that lets ParaView open the snapshots.

The file is written as `<name>.partial` and renamed when the run ends well, so a
failed run never clobbers earlier results and a finished file is never half written.
"""
import os
import sys
from contextlib import contextmanager

import h5py
import numpy as np

from . import faults
from .errors import OutputError


@contextmanager
def _writing(path):
    """A full disk or an unwritable folder: one line naming the file (OutputError)."""
    try:
        faults.check_disk()
        yield
    except OSError as err:
        raise OutputError(f"cannot write {path}: {err}") from None


def _resume_source(partial, candidates):
    """The first existing file of `candidates` to continue from; a `.partial` that is
    about to be opened anew is moved aside first (opening it would truncate it)."""
    source = next((c for c in candidates if os.path.exists(c)), None)
    if source == partial:
        source = partial + ".resumed"
        os.replace(partial, source)
    return source


def _copy_snapshots(source, into, last_step, what):
    """Copy the snapshot groups up to `last_step` of the file `source` into the group
    `into`; returns the copied step names, or None (with a warning) if it is unreadable.
    A `.resumed` file is removed once copied."""
    try:
        with h5py.File(source, "r") as old:
            names = sorted((name for name in old.get("snapshots", {}) if int(name) <= last_step), key=int)
            for name in names:
                old.copy(old["snapshots"][name], into, name=name)
    except (OSError, KeyError, ValueError) as err:
        print(f"pdem: warning: the snapshots before step {last_step} in {what} are lost ({source} is unreadable: "
              f"{err})", file=sys.stderr)
        return None
    if source.endswith(".resumed"):
        os.remove(source)
    return names


class ResultsWriter:
    """The root's results file. `resume` (a checkpoint.Checkpoint): continue the run's
    file: the series up to the checkpoint's step from the checkpoint, the snapshots up
    to it from the results file the run left (finished or .partial), if it left one."""

    def __init__(self, path, scene_text, version, n_ranks, flush_every=256, resume=None):
        self.path = os.path.abspath(path)
        self.partial = self.path + ".partial"
        source = None
        if resume is not None:        # this file as the run left it, or the run's own (with --out elsewhere)
            run_file = resume.results_file
            source = _resume_source(self.partial, [self.partial, self.path, run_file + ".partial", run_file])
        with _writing(self.partial):
            self.file = h5py.File(self.partial, "w")
        self.file.attrs["scene"] = scene_text
        self.file.attrs["pdem_version"] = version
        self.file.attrs["n_ranks"] = n_ranks
        self.series = self.file.create_group("series")
        self.snapshots = self.file.create_group("snapshots")
        self.snapshot_times = []
        self.xdmf_scalars = ()
        self.flush_every = flush_every
        self.rows = 0          # rows appended (written + pending)
        self.pending = []
        if resume is not None:
            with _writing(self.partial):
                self._continue(resume, source)

    def _continue(self, checkpoint, source):
        for key, values in checkpoint.series.items():
            self._create_series(key, values)
            self.series[key].resize(len(values), axis=0)
            self.series[key][:] = values
        self.rows = min((len(v) for v in checkpoint.series.values()), default=0)
        if source is not None:
            for name in _copy_snapshots(source, self.snapshots, checkpoint.step, self.path) or ():
                group = self.snapshots[name]
                self.snapshot_times.append((int(name), float(group.attrs["time"]), len(group["id"])))
        elif checkpoint.step > 0:
            print(f"pdem: warning: no results file of the interrupted run: the snapshots before step "
                  f"{checkpoint.step} are lost (the series are in the checkpoint)", file=sys.stderr)
        self.file.flush()

    def _create_series(self, key, block):
        dtype = block.dtype if block.dtype.kind in "iu" else np.float64
        self.series.create_dataset(key, shape=(0,) + block.shape[1:], maxshape=(None,) + block.shape[1:],
                                   dtype=dtype, chunks=(256,) + block.shape[1:])

    def series_so_far(self):
        """Every series row appended so far (for a checkpoint)."""
        self.flush()
        return {key: self.series[key][()] for key in self.series}

    def add_group(self, name, arrays, attrs=None):
        group = self.file.require_group(name)
        for key, value in arrays.items():
            group[key] = value
        for key, value in (attrs or {}).items():
            group.attrs[key] = value

    def append_series(self, row):
        """Rows are buffered and written in blocks: one resize per block, not per row."""
        self.pending.append(row)
        self.rows += 1
        if len(self.pending) >= self.flush_every:
            self.flush()

    def flush(self):
        if not self.pending:
            return
        with _writing(self.partial):
            start = self.rows - len(self.pending)
            for key in self.pending[0]:
                block = np.asarray([row[key] for row in self.pending])
                if key not in self.series:
                    self._create_series(key, block)
                dset = self.series[key]
                dset.resize(start + len(block), axis=0)
                dset[start:] = block
            self.pending = []
            self.file.flush()

    def close(self, success=True):
        """success: flush and rename into place; otherwise keep what is there as .partial."""
        if not success:
            try:
                self.flush()
            except OutputError:
                pass
            self.file.close()
            return
        self.flush()
        with _writing(self.path):
            self.file.close()
            os.replace(self.partial, self.path)
            write_xdmf(self.path, self.snapshot_times, self.xdmf_scalars)


class SnapshotRows:
    """/snapshots/<step> made at its full size (prepare), filled part by part in id order
    (consume), then flushed (finish); a snapshot that failed half way is removed
    (discard), so the file never holds a half-written one."""

    def __init__(self, writer, step, time, names):
        self.writer, self.step, self.time, self.names = writer, step, time, list(names)
        self.group = None
        self.rows = 0

    def prepare(self, shapes, dtypes):
        with _writing(self.writer.partial):
            self.group = self.writer.snapshots.create_group(str(self.step))
            self.group.attrs["time"] = self.time
            for name, shape, dtype in zip(self.names, shapes, dtypes):
                self.group.create_dataset(name, shape=shape, dtype=dtype)
            self.rows = shapes[0][0] if shapes else 0

    def consume(self, first, arrays):
        with _writing(self.writer.partial):
            for name, array in zip(self.names, arrays):
                self.group[name][first:first + len(array)] = array

    def finish(self):
        with _writing(self.writer.partial):
            self.writer.file.flush()          # a kill -9 later leaves the file readable up to here
        self.writer.snapshot_times.append((self.step, self.time, self.rows))

    def discard(self):
        if self.group is not None:
            try:
                del self.writer.snapshots[str(self.step)]
            except (OSError, KeyError):
                pass
            self.group = None


def write_snapshot_in_id_order(domain, writer, step, time, fields, **part):
    """A gathered snapshot: every rank's `fields` (id first) streamed to the root's
    `writer` (None on the other ranks) in id order, part by part (stream_in_key_order;
    `part`: its part_rows), so the root holds one part of the rows, not all; a snapshot
    that fails half way is removed from the file before the error goes on."""
    rows = SnapshotRows(writer, step, time, fields) if writer is not None else None
    if rows is None and domain.size == 1:
        return
    try:        # the other ranks send though the root has no file
        domain.stream_in_key_order(fields["id"], tuple(fields.values()),
                                   rows.consume if rows else _ignore_rows, rows.prepare if rows else None, **part)
    except Exception:
        if rows is not None:
            rows.discard()
        raise
    if rows is not None:
        rows.finish()


def _ignore_rows(first, arrays):
    pass


def write_xdmf(h5_path, snapshots, scalars=()):
    """A temporal collection of polyvertex grids over /snapshots/<step>; `scalars`
    names further per-particle fields (e.g. T_surface) to show."""
    name = os.path.basename(h5_path)
    grids = []
    for step, time, n in snapshots:
        base = f"{name}:/snapshots/{step}"
        def item(field, dims, kind="Float", precision=8):
            return (f'<DataItem Dimensions="{dims}" NumberType="{kind}" Precision="{precision}" '
                    f'Format="HDF">{base}/{field}</DataItem>')
        extra = "".join(f'\n      <Attribute Name="{s}" AttributeType="Scalar" Center="Node">{item(s, n)}</Attribute>'
                        for s in scalars)
        grids.append(f"""    <Grid Name="step {step}" GridType="Uniform">
      <Time Value="{time!r}"/>
      <Topology TopologyType="Polyvertex" NumberOfElements="{n}"/>
      <Geometry GeometryType="XYZ">{item("x", f"{n} 3")}</Geometry>
      <Attribute Name="id" AttributeType="Scalar" Center="Node">{item("id", n, "Int")}</Attribute>
      <Attribute Name="radius" AttributeType="Scalar" Center="Node">{item("radius", n)}</Attribute>
      <Attribute Name="velocity" AttributeType="Vector" Center="Node">{item("v", f"{n} 3")}</Attribute>
      <Attribute Name="omega" AttributeType="Vector" Center="Node">{item("omega", f"{n} 3")}</Attribute>{extra}
    </Grid>""")
    text = ('<?xml version="1.0" ?>\n<Xdmf Version="3.0">\n  <Domain>\n'
            '   <Grid Name="particles" GridType="Collection" CollectionType="Temporal">\n'
            + "\n".join(grids) + "\n   </Grid>\n  </Domain>\n</Xdmf>\n")
    path = os.path.splitext(h5_path)[0] + ".xdmf"
    tmp = path + ".partial"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)
    return path


def rank_file_name(path, rank):
    stem = os.path.splitext(os.path.abspath(path))[0]
    return f"{stem}.rank{rank:04d}.h5"


class RankSnapshots:
    """per_rank snapshots: every rank writes its own particles to <stem>.rankNNNN.h5;
    the root's results file joins them with HDF5 virtual datasets (same layout as
    gathered snapshots, rows in rank order instead of id order)."""

    def __init__(self, path, rank, resume_step=None):
        """resume_step: keep the snapshots up to that step of this rank's earlier file."""
        self.path = rank_file_name(path, rank)
        self.partial = self.path + ".partial"
        source = _resume_source(self.partial, [self.partial, self.path]) if resume_step is not None else None
        with _writing(self.partial):
            self.file = h5py.File(self.partial, "w")
            if source is not None:
                _copy_snapshots(source, self.file.require_group("snapshots"), resume_step, self.path)

    def write(self, step, time, fields):
        with _writing(self.partial):
            group = self.file.create_group(f"snapshots/{step}")
            group.attrs["time"] = time
            for name, value in fields.items():
                group[name] = value
            self.file.flush()          # a kill -9 later leaves the file readable up to here

    def close(self, success=True):
        self.file.close()
        if success:
            with _writing(self.path):
                os.replace(self.partial, self.path)


def add_virtual_snapshot(writer, step, time, counts, results_path, fields):
    """/snapshots/<step> of the results file as virtual datasets over the rank files
    (source names relative to the results file, so the folder can be moved)."""
    group = writer.snapshots.create_group(str(step))
    group.attrs["time"] = time
    total = int(np.sum(counts))
    for name, value in fields.items():
        tail, dtype = value.shape[1:], value.dtype
        layout = h5py.VirtualLayout(shape=(total,) + tail, dtype=dtype)
        start = 0
        for rank, count in enumerate(counts):
            count = int(count)
            if count:
                source = os.path.basename(rank_file_name(results_path, rank))
                layout[start:start + count] = h5py.VirtualSource(source, f"snapshots/{step}/{name}",
                                                                 shape=(count,) + tail)
            start += count
        group.create_virtual_dataset(name, layout)
    writer.snapshot_times.append((step, time, total))
