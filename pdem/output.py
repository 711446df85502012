"""HDF5 results (h5py) and the XDMF file that lets ParaView open the snapshots.

The file is written as `<name>.partial` and renamed when the run ends well, so a
failed run never clobbers earlier results and a finished file is never half written.
"""
import os

import h5py
import numpy as np


class ResultsWriter:
    def __init__(self, path, scene_text, version, n_ranks, flush_every=256):
        self.path = os.path.abspath(path)
        self.partial = self.path + ".partial"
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
        start = self.rows - len(self.pending)
        for key in self.pending[0]:
            block = np.asarray([row[key] for row in self.pending])
            if key not in self.series:
                dtype = block.dtype if block.dtype.kind in "iu" else np.float64
                self.series.create_dataset(key, shape=(0,) + block.shape[1:], maxshape=(None,) + block.shape[1:],
                                           dtype=dtype, chunks=(256,) + block.shape[1:])
            dset = self.series[key]
            dset.resize(start + len(block), axis=0)
            dset[start:] = block
        self.pending = []
        self.file.flush()

    def snapshot(self, step, time, fields):
        """fields: id, x, v, omega, radius (+ model fields such as T), written in id order."""
        order = np.argsort(fields["id"])
        group = self.snapshots.create_group(str(step))
        group.attrs["time"] = time
        for name, value in fields.items():
            group[name] = value[order]
        self.snapshot_times.append((step, time, len(order)))

    def close(self, success=True):
        self.flush()
        self.file.close()
        if success:
            os.replace(self.partial, self.path)
            write_xdmf(self.path, self.snapshot_times, self.xdmf_scalars)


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

    def __init__(self, path, rank):
        self.path = rank_file_name(path, rank)
        self.partial = self.path + ".partial"
        self.file = h5py.File(self.partial, "w")

    def write(self, step, time, fields):
        group = self.file.create_group(f"snapshots/{step}")
        group.attrs["time"] = time
        for name, value in fields.items():
            group[name] = value

    def close(self, success=True):
        self.file.close()
        if success:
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
