"""Particle state (structure of arrays) and the readers of start-state files."""
import csv
import itertools
import os

import numpy as np

from .errors import InputFileError
from .ids import ID_LIMIT


class ParticleState:
    """Owned particles first, ghosts after (n_owned <= len). float64 arrays, int64 ids."""

    def __init__(self, x, v, radius, density, omega=None, ids=None):
        n = len(radius)
        self.x = np.ascontiguousarray(x, dtype=np.float64).reshape(n, 3)
        self.v = np.ascontiguousarray(v, dtype=np.float64).reshape(n, 3)
        self.omega = (np.zeros((n, 3)) if omega is None
                      else np.ascontiguousarray(omega, dtype=np.float64).reshape(n, 3))
        self.radius = np.ascontiguousarray(radius, dtype=np.float64)
        density = np.broadcast_to(np.asarray(density, dtype=np.float64), (n,))
        self.mass = density * (4.0 / 3.0) * np.pi * self.radius ** 3
        self.inertia = 0.4 * self.mass * self.radius ** 2
        self.ids = (np.arange(n, dtype=np.int64) if ids is None
                    else np.ascontiguousarray(ids, dtype=np.int64))
        self.n_owned = n

    def __len__(self):
        return len(self.radius)

    @classmethod
    def from_fields(cls, fields):
        """A state from a dict of FIELDS arrays (mass and inertia as given)."""
        state = cls.__new__(cls)
        for name in cls.FIELDS:
            setattr(state, name, np.ascontiguousarray(fields[name]))
        state.n_owned = len(state.radius)
        return state

    def fields(self, rows=slice(None)):
        return {name: getattr(self, name)[rows] for name in self.FIELDS}

    def drop_ghosts(self):
        if len(self.radius) > self.n_owned:
            for name in self.FIELDS:
                setattr(self, name, np.ascontiguousarray(getattr(self, name)[:self.n_owned]))

    def append_ghosts(self, fields):
        """Ghost copies after the owned particles (the state must hold none yet)."""
        for name in self.FIELDS:
            setattr(self, name, np.ascontiguousarray(np.concatenate([getattr(self, name), fields[name]])))

    FIELDS = ("x", "v", "omega", "radius", "mass", "inertia", "ids")

    def permute(self, order):
        """Reorder every per-particle array (spatial sorting on neighbour rebuilds),
        through spare buffers so rebuilds allocate nothing."""
        spare = self.__dict__.setdefault("_spare", {})
        for name in self.FIELDS:
            current = getattr(self, name)
            buffer = spare.get(name)
            if buffer is None or buffer.shape != current.shape:
                buffer = np.empty_like(current)
            np.take(current, order, axis=0, out=buffer)
            spare[name] = current
            setattr(self, name, buffer)


class FileState:
    """What a start-state file provides; the box and density only where the format has them."""

    def __init__(self, x, v, radius, omega=None, ids=None, density=None, box=None, temperature=None):
        self.x, self.v, self.radius = x, v, radius
        self.omega, self.ids, self.density, self.box = omega, ids, density, box
        self.temperature = temperature      # per particle [K], for the thermal models
        self.first_row = 0                  # of a chunk of the file: its rows' number when it has no ids

    FIELDS = ("x", "v", "radius", "omega", "ids", "density", "temperature")

    @classmethod
    def empty_like(cls, piece, n):
        """n rows of the fields `piece` has, to be filled (put)."""
        def empty(name):
            value = getattr(piece, name)
            return None if value is None else np.empty((n,) + value.shape[1:], dtype=value.dtype)
        return cls(*(empty(name) for name in cls.FIELDS[:5]), empty("density"), piece.box, empty("temperature"))

    def put(self, first, piece):
        """piece's rows into rows first, first + 1, ... of this state."""
        for name in self.FIELDS:
            value = getattr(piece, name)
            if value is not None:
                getattr(self, name)[first:first + len(value)] = value

    def rows(self, keep):
        """The particles where `keep` (a mask or indices) holds, ids made explicit."""
        def part(value):
            return None if value is None else value[keep]
        return FileState(part(self.x), part(self.v), part(self.radius), part(self.omega), _ids(self)[keep],
                         part(self.density), self.box, part(self.temperature))


# rows per read of an HDF5 start-state file: memory O(chunk) however many particles it holds
CHUNK_ROWS = 1 << 16


class StartFile:
    """A start-state file as a run sees it. derive needs its summary (count, sizes,
    density, box, whether it has temperatures) and the per-particle checks; the start
    needs each rank's slab of it. An HDF5 file (columns or a pdem results file) is read
    in hyperslabs of CHUNK_ROWS rows wherever it is needed, so no rank holds more than a
    chunk and its slab; a text file (CSV, LAMMPS data) is parsed whole, once, by the
    rank that scans it (`whole`), which hands each rank its slab (domain.scatter_owned)."""

    def __init__(self, path):
        self.path = path
        self.hdf5 = os.path.splitext(path)[1].lower() in (".h5", ".hdf5")
        self.whole = None
        self.n = 0
        self.box = self.density = None      # where the format has them (LAMMPS data)
        self.has_temperature = False

    @classmethod
    def scan(cls, path):
        """Summary of the file and every per-particle value check (InputFileError, one
        line, naming the ids); ids unique within the file are checked whole for a text
        file and per chunk for HDF5 (wholly at the start: domain.repeated_ids)."""
        start = cls(path)
        if not start.hdf5:
            start.whole = read_state_file(path)
        count, d_sum, d3_sum, d_min, d_max = 0, 0.0, 0.0, np.inf, 0.0
        for chunk in start.chunks():
            diameter = 2.0 * chunk.radius
            count += len(diameter)
            with np.errstate(over="ignore"):    # absurd radii: refused later by the box, not by a warning
                d_sum += float(diameter.sum())
                d3_sum += float(np.sum(diameter ** 3))
            d_min, d_max = min(d_min, float(diameter.min())), max(d_max, float(diameter.max()))
            start.has_temperature = chunk.temperature is not None
            start.box = chunk.box
            if chunk.density is not None:
                start.density = float(np.mean(chunk.density))    # LAMMPS data: one chunk, the whole file
        if count == 0:
            raise InputFileError("holds no particles")
        if count >= ID_LIMIT:
            raise InputFileError(f"holds {count} particles; at most {ID_LIMIT - 1} are supported")
        start.n = count
        start.mean_diameter, start.mean_d3 = d_sum / count, d3_sum / count
        start.min_diameter, start.max_diameter = d_min, d_max
        return start

    def summary(self):
        """This summary without the parsed text (what the other ranks are sent)."""
        copy = StartFile.__new__(StartFile)
        copy.__dict__.update(self.__dict__, whole=None)
        return copy

    def chunks(self):
        """The file as FileStates of at most CHUNK_ROWS rows (a parsed text file: one),
        each value-checked."""
        if self.whole is not None:
            yield self.whole
            return
        if not self.hdf5:
            raise InputFileError("a text start-state file is parsed by one rank only")   # a bug, not bad input
        import h5py
        try:
            with h5py.File(self.path, "r") as f:
                n, rows = _hdf5_rows(f)
                for first in range(0, n, CHUNK_ROWS):
                    chunk = rows(first, min(n, first + CHUNK_ROWS))
                    _check_values(chunk)
                    yield chunk
        except InputFileError:
            raise
        except (ValueError, KeyError, IndexError, OSError, TypeError) as err:
            raise InputFileError(f"cannot read it ({' '.join(str(err).split())})") from None

    def placement_problem(self, box, walls, tolerance):
        """None, or why some particle cannot start in this box (centres outside the
        walls, or far outside a periodic box): check_placement's per-particle checks,
        chunk by chunk. Pairs are checked at the start, on each rank's slab."""
        box = np.asarray(box, dtype=np.float64)
        bad = {"far": [], "walls": []}
        counts = {"far": 0, "walls": 0}
        for chunk in self.chunks():
            for kind, mask in _misplaced(chunk, box, walls, tolerance).items():
                ids = _ids(chunk)[mask]
                counts[kind] += len(ids)
                bad[kind].extend(ids[:5 - len(bad[kind])].tolist())      # the first five named
        return _misplaced_message(bad, counts, box, tolerance)

    def slab(self, box, owns=None):
        """The rows of the particles this rank owns (`owns` of the wrapped positions;
        None: all of them), positions wrapped into the box, read chunk by chunk. From an HDF5 file the rows
        are counted first from the positions alone, so the slab is filled in place: a
        rank holds its slab once, plus a chunk."""
        from .box import wrap_all

        def wrapped(x, v):
            x, v = x.copy(), v.copy()
            wrap_all(x, v, box.lengths, box.periodic_y, 0.0, 0.0)
            return x, v
        if owns is None:
            owns = _all_rows
        if self.whole is not None:
            chunk = self.whole
            x, v = wrapped(chunk.x, chunk.v)
            chunk = FileState(x, v, chunk.radius, chunk.omega, _ids(chunk), chunk.density, chunk.box,
                              chunk.temperature)
            return chunk.rows(owns(x))
        count = 0
        for x in self._positions():
            count += int(np.count_nonzero(owns(wrapped(x, np.zeros_like(x))[0])))
        slab, at = None, 0
        for chunk in self.chunks():
            chunk.x, chunk.v = wrapped(chunk.x, chunk.v)
            piece = chunk.rows(owns(chunk.x))
            if slab is None:
                slab = FileState.empty_like(piece, count)
            slab.put(at, piece)
            at += len(piece.radius)
        if at != count:
            raise InputFileError(f"changed while it was read ({count} then {at} rows of this slab)")
        return slab

    def _positions(self):
        """The positions of an HDF5 file, chunk by chunk (values checked by chunks())."""
        import h5py
        with h5py.File(self.path, "r") as f:
            n, rows = _hdf5_rows(f)
            for first in range(0, n, CHUNK_ROWS):
                yield np.asarray(rows.positions(first, min(n, first + CHUNK_ROWS)), dtype=np.float64)


def _all_rows(x):
    return np.ones(len(x), dtype=bool)


def _ids(state):
    """A file's ids, or its row numbers where it has none (chunks: counted from their first row)."""
    if state.ids is not None:
        return state.ids
    return np.arange(state.first_row, state.first_row + len(state.radius), dtype=np.int64)


def _hdf5_rows(f):
    """(number of particles, rows(first, stop) -> FileState) of an open HDF5 start-state
    file: a pdem results file (its last snapshot) or columns x,y,z,vx,vy,vz,radius
    (optional id, wx,wy,wz, T). Every dataset read must hold one row per particle."""
    if "snapshots" in f:
        last = f["snapshots"][max(f["snapshots"], key=int)]
        names = ["x", "v", "radius", "omega", "id"] + (["T_vol"] if "T_vol" in last else [])
        source = last
    else:
        missing = [c for c in _COLUMNS if c not in f]
        if missing:
            raise InputFileError(f"missing columns {missing}; needed: x,y,z,vx,vy,vz,radius (optional id, T)")
        names = [c for c in _COLUMNS + ("wx", "wy", "wz", "id", "T") if c in f]
        source = f
    n = len(source["radius"]) if hasattr(source["radius"], "shape") and source["radius"].shape else 0
    for name in names:
        if not hasattr(source[name], "shape") or source[name].shape[:1] != (n,):
            raise InputFileError(f"{name} must hold one row per particle like radius ({n}), "
                                 f"got shape {getattr(source[name], 'shape', 'a group')}")

    def rows(first, stop):
        if source is f:
            state = _columns_to_state(lambda c: f[c][first:stop], lambda c: c in f)
        else:
            state = FileState(*(source[name][first:stop] for name in ("x", "v", "radius", "omega", "id")),
                              temperature=source["T_vol"][first:stop] if "T_vol" in source else None)
        state.first_row = first
        return state

    def positions(first, stop):
        if source is f:
            return np.column_stack([f[c][first:stop] for c in "xyz"])
        return source["x"][first:stop]
    rows.positions = positions
    return n, rows


def read_state_file(path):
    """The start state of a .csv, .h5 (columns, or a pdem results file) or LAMMPS data
    file, refused (InputFileError, one line) unless every value is usable: one finite
    position, velocity and positive radius per particle, unique ids in [0, ID_LIMIT)."""
    ext = os.path.splitext(path)[1].lower()
    if not os.path.isfile(path):
        raise InputFileError("file not found")
    try:
        if ext == ".csv":
            state = _read_csv(path)
        elif ext in (".h5", ".hdf5"):
            state = _read_hdf5(path)
        else:
            state = _read_lammps_data(path)
        _check_values(state)
    except InputFileError:
        raise
    except (ValueError, KeyError, IndexError, OSError, TypeError, csv.Error) as err:
        # csv.Error and TypeError (an HDF5 group where a column belongs, strings where
        # numbers belong) are no ValueErrors; the reason is joined into one line (the
        # CLI prints one line)
        raise InputFileError(f"cannot read it ({' '.join(str(err).split())})") from None
    return state


def listing(values, limit=5):
    """'3, 7, 12 (14 in all)': at most `limit` of them, plus the count."""
    values = list(values)
    shown = ", ".join(str(v) for v in values[:limit])
    return shown + (f" ... ({len(values)} in all)" if len(values) > limit else "")


def _number(v):
    return f"{float(v):.15g}"


def _integer_ids(column):
    """Ids as int64, refused unless whole numbers in [0, ID_LIMIT) (CSV columns are read
    as floats: checked before the cast, which would turn NaN or 1e30 into garbage)."""
    raw = np.asarray(column)
    if raw.ndim != 1:
        raise InputFileError("the id column must hold one id per particle")
    if raw.dtype.kind in "iu":
        bad = (raw < 0) | (raw >= ID_LIMIT)
    elif raw.dtype.kind == "f":
        with np.errstate(invalid="ignore"):
            bad = ~np.isfinite(raw) | (raw < 0) | (raw >= ID_LIMIT) | (raw != np.round(raw))
    else:
        raise InputFileError(f"ids must be integers, not {raw.dtype}")
    if bad.any():
        raise InputFileError(f"ids must be whole numbers in [0, {ID_LIMIT - 1}] (pdem's id range): "
                             f"{listing(_number(v) for v in raw[bad])}; renumber the particles, "
                             "or drop the id column (rows are then numbered from 0)")
    return raw.astype(np.int64)


def _check_values(state):
    """Shapes and values of every per-particle array; names the offending ids."""
    for name in ("x", "v", "omega", "radius", "temperature", "density"):
        if getattr(state, name) is not None:      # numbers (an HDF5 file may hold strings)
            setattr(state, name, np.asarray(getattr(state, name), dtype=np.float64))
    radius = state.radius
    if radius.ndim != 1:
        raise InputFileError("radius must hold one value per particle")
    n = len(radius)
    if n == 0:
        raise InputFileError("holds no particles")
    if n >= ID_LIMIT:
        raise InputFileError(f"holds {n} particles; at most {ID_LIMIT - 1} are supported")
    for name in ("x", "v", "omega"):
        value = getattr(state, name)
        if value is not None and np.shape(value) != (n, 3):
            raise InputFileError(f"{name} must hold three components per particle, got shape {np.shape(value)}")
    for name, label in (("ids", "id"), ("temperature", "T"), ("density", "density")):
        value = getattr(state, name)
        if value is not None and np.shape(value) != (n,):
            raise InputFileError(f"the {label} column must hold one value per particle, got shape {np.shape(value)}")
    if state.ids is not None:
        state.ids = _integer_ids(state.ids)
        unique, counts = np.unique(state.ids, return_counts=True)
        if len(unique) != n:
            raise InputFileError(f"particle ids must be unique; repeated: {listing(unique[counts > 1])}")
    ids = _ids(state)
    for name, what in (("x", "position x,y,z"), ("v", "velocity vx,vy,vz"), ("omega", "spin wx,wy,wz")):
        value = getattr(state, name)
        if value is not None:
            bad = ~np.all(np.isfinite(value), axis=1)
            if bad.any():
                raise InputFileError(f"every {what} must be finite; not so for ids {listing(ids[bad])}")
    bad = ~(np.isfinite(radius) & (radius > 0))
    if bad.any():
        raise InputFileError(f"every radius must be positive and finite; not so for ids {listing(ids[bad])}")
    if state.density is not None:
        bad = ~(np.isfinite(state.density) & (state.density > 0))
        if bad.any():
            raise InputFileError(f"every density must be positive and finite; not so for ids {listing(ids[bad])}")
    if state.temperature is not None:
        bad = ~(np.isfinite(state.temperature) & (state.temperature > 0))
        if bad.any():
            raise InputFileError(f"every temperature T must be positive and finite [K]; not so for ids {listing(ids[bad])}")
    if state.box is not None:
        if np.shape(state.box) != (3,) or not np.all(np.isfinite(state.box) & (np.asarray(state.box) > 0)):
            raise InputFileError(f"the box must have three positive finite edges, got {list(np.ravel(state.box))}")


def _misplaced(state, box, walls, tolerance):
    """{"far": mask, "walls": mask} of the particles that cannot start in this box:
    more than a box length outside a periodic box (a results file is wrapped only at
    rebuilds; farther out is another origin or junk, and the wrap x - L floor(x/L) loses
    the position), centres outside the walls or deeper in one than `tolerance` d."""
    x, radius = np.asarray(state.x, dtype=np.float64), np.asarray(state.radius, dtype=np.float64)
    periodic = np.array([True, not walls, True])
    out = {"far": np.any(periodic & ((x < -box) | (x >= 2 * box)), axis=1), "walls": np.zeros(len(radius), dtype=bool)}
    if walls:
        y, gap, height = x[:, 1], tolerance * 2 * radius, box[1]
        out["walls"] = ~out["far"] & ((y < 0) | (y > height) | (y - radius < -gap) | (y + radius > height + gap))
    return out


def _misplaced_message(bad, counts, box, tolerance):
    """The line for the first kind of misplaced particle found (bad: up to five ids each)."""
    def named(kind):
        shown = ", ".join(str(v) for v in bad[kind])
        return shown + (f" ... ({counts[kind]} in all)" if counts[kind] > len(bad[kind]) else "")
    if counts["far"]:
        return (f"particles with ids {named('far')} lie more than one box length outside the periodic box "
                f"{[float(v) for v in box]} m (pdem boxes start at the origin); shift the positions or fix box.size")
    if counts["walls"]:
        return (f"particles with ids {named('walls')} lie outside the walls at y = 0 and y = H = {box[1]:.6g} m "
                f"or overlap one by more than particles.overlap_tolerance = {tolerance:g} of their diameter; "
                "move them between the walls, enlarge box.size, or raise particles.overlap_tolerance")
    return None


SHOWN_PAIRS = 5      # the deepest overlaps a refusal names


def overlapping_pairs(x, radius, ids, counted, lengths, periodic, tolerance):
    """The pairs overlapping by more than `tolerance` of the smaller diameter that this
    set counts: those whose particle of the smaller id is `counted` (a rank counts the
    pairs of its owned particles, ghosts only as partners, so a pair across slab faces
    is counted once). Positions within [0, L) along the `periodic` axes (nearest image
    there; edges >= 2 d_max). Returns (number, the SHOWN_PAIRS deepest as (overlap, id_a,
    id_b, coincident), how many of them meet across the y faces), found with cKDTree."""
    from scipy.spatial import cKDTree
    if len(radius) < 2:
        return 0, [], 0
    lengths = np.asarray(lengths, dtype=np.float64)
    periodic = np.asarray(periodic, dtype=bool)
    inside = np.where(periodic, np.minimum(x, np.nextafter(lengths, 0.0)), x)     # -tiny mod L rounds to L
    tree = cKDTree(inside, boxsize=np.where(periodic, lengths, 0.0))
    pairs = tree.query_pairs(2.0 * radius.max(), output_type="ndarray")
    if len(pairs) == 0:
        return 0, [], 0
    i, j = pairs[:, 0], pairs[:, 1]
    first = np.where(ids[i] < ids[j], i, j)
    delta = inside[i] - inside[j]
    delta -= periodic * np.rint(delta / lengths) * lengths           # nearest image
    overlap = (radius[i] + radius[j] - np.sqrt(np.sum(delta ** 2, axis=1))) / (2 * np.minimum(radius[i], radius[j]))
    bad = np.flatnonzero((overlap > tolerance) & counted[first])
    across_y = int(np.sum(np.abs(inside[i[bad], 1] - inside[j[bad], 1]) > 0.5 * lengths[1]))
    deepest = bad[np.argsort(-overlap[bad], kind="stable")][:SHOWN_PAIRS]
    shown = [(float(overlap[k]), *sorted((int(ids[i[k]]), int(ids[j[k]]))), bool(not np.any(delta[k])))
             for k in deepest]
    return len(bad), shown, across_y


def overlap_message(found, tolerance, lees_edwards):
    """None, or the line naming the pairs overlapping beyond the tolerance; `found`: the
    overlapping_pairs of every rank."""
    count = sum(f[0] for f in found)
    if count == 0:
        return None
    shown = sorted((s for f in found for s in f[1]), key=lambda s: (-s[0], s[1], s[2]))[:SHOWN_PAIRS]
    hint = ""
    if lees_edwards and sum(f[2] for f in found) > 0.5 * count:
        hint = (" (most of them meet across the y faces: a Lees-Edwards state saved at a strain is read "
                "with a zero image offset, so its images no longer match)")
    pairs = ", ".join(f"{a} and {b} ({'coincident' if same else f'{overlap:.3g}'})" for overlap, a, b, same in shown)
    more = f" ... ({count} in all)" if count > len(shown) else ""
    return (f"{count} pair(s) of particles overlap by more than particles.overlap_tolerance = {tolerance:g} "
            f"of the smaller diameter{hint}; ids (overlap / d): {pairs}{more}; "
            "move them apart (or remove duplicates), or raise particles.overlap_tolerance")


def check_placement(state, box, walls, tolerance, lees_edwards=False):
    """None, or why the particles of a whole start state cannot start in this box:
    misplaced particles (_misplaced), or pairs overlapping by more than `tolerance` of the
    smaller diameter (coincident ones included), periodic along the periodic axes."""
    box = np.asarray(box, dtype=np.float64)
    masks = _misplaced(state, box, walls, tolerance)
    ids = _ids(state)
    problem = _misplaced_message({k: ids[m][:5].tolist() for k, m in masks.items()},
                                 {k: int(m.sum()) for k, m in masks.items()}, box, tolerance)
    if problem:
        return problem
    periodic = np.array([True, not walls, True])
    x = np.asarray(state.x, dtype=np.float64).copy()
    for axis in np.flatnonzero(periodic):
        x[:, axis] = np.mod(x[:, axis], box[axis])
    radius = np.asarray(state.radius, dtype=np.float64)
    found = overlapping_pairs(x, radius, ids, np.ones(len(radius), dtype=bool), box, periodic, tolerance)
    return overlap_message([found], tolerance, lees_edwards)


_COLUMNS = ("x", "y", "z", "vx", "vy", "vz", "radius")


def _columns_to_state(get, has):
    missing = [c for c in _COLUMNS if not has(c)]
    if missing:
        raise InputFileError(f"missing columns {missing}; needed: x,y,z,vx,vy,vz,radius (optional id, T)")
    # contiguous copies of the columns: a parsed block is not kept alive by a view of it
    def vector(names):
        return np.column_stack([get(c) for c in names]).astype(np.float64, copy=False)

    def column(name, dtype=np.float64):
        return np.ascontiguousarray(get(name), dtype=dtype)
    x, v = vector("xyz"), vector(("vx", "vy", "vz"))
    omega = vector(("wx", "wy", "wz")) if has("wx") and has("wy") and has("wz") else None
    ids = column("id", None) if has("id") else None       # checked, then int64: _integer_ids
    temperature = column("T") if has("T") else None
    return FileState(x, v, column("radius"), omega, ids, temperature=temperature)


CSV_BLOCK = 1 << 16       # lines converted at a time: a file is held as floats, not as strings


def _read_csv(path):
    # utf-8-sig: a byte-order mark must not hide the first column name
    with open(path, newline="", encoding="utf-8-sig") as fh:
        reader = csv.reader(line for line in fh if line.strip() and not line.startswith("#"))
        header = next(reader, None)
        if header is None:
            raise InputFileError("is empty; it needs a header line x,y,z,vx,vy,vz,radius (optional id, T) and a line per particle")
        header = [h.strip() for h in header]
        repeated = sorted({h for h in header if header.count(h) > 1})
        if repeated:
            raise InputFileError(f"repeated columns {repeated} in the header line")
        blocks, line = [], 0
        while True:
            rows = list(itertools.islice(reader, CSV_BLOCK))
            if not rows:
                break
            blocks.append(_csv_block(rows, len(header), line))
            line += len(rows)
    data = np.concatenate(blocks) if blocks else np.empty((0, len(header)))
    index = {name: k for k, name in enumerate(header)}
    return _columns_to_state(lambda c: data[:, index[c]], lambda c: c in index)


def _csv_block(rows, width, first_line):
    """Rows of text as floats (numpy converts them in C); a row of another length or a
    value that is no number is named by its data line."""
    try:
        block = np.array(rows, dtype=np.float64)
        if block.shape == (len(rows), width):
            return block
    except ValueError:
        pass
    block = np.empty((len(rows), width))
    for k, row in enumerate(rows):
        # every row exactly as long as the header (a reshape would shift short rows silently)
        if len(row) != width:
            raise InputFileError(f"data line {first_line + k + 1} has {len(row)} values, the header line {width} columns")
        try:
            block[k] = [float(v) for v in row]
        except ValueError:
            text = ",".join(row)
            raise InputFileError(f"data line {first_line + k + 1} holds a value that is not a number: {text[:60]!r}") from None
    return block


def _read_hdf5(path):
    import h5py
    with h5py.File(path, "r") as f:     # a pdem results file starts from its last snapshot
        n, rows = _hdf5_rows(f)
        return rows(0, n)


def _read_lammps_data(path):
    """LAMMPS data file, atom style sphere: id type diameter density x y z [ix iy iz].
    Read line by line, the Atoms and Velocities sections converted to floats in blocks
    of CSV_BLOCK lines (the file is never held as text)."""
    box = [None, None, None]
    seen, current = set(), None
    blocks = {"Atoms": [], "Velocities": []}        # float arrays, 7 values per line
    pending = {"Atoms": [], "Velocities": []}       # split lines not yet converted

    def convert(name):
        rows = pending[name]
        if any(len(row) < 7 for row in rows):
            raise InputFileError(f"every {name} line needs 7 values ("
                                 + ("id type diameter density x y z: atom style sphere)" if name == "Atoms" else "id vx vy vz wx wy wz)"))
        if rows:
            blocks[name].append(np.array([row[:7] for row in rows], dtype=np.float64))
        rows.clear()
    with open(path) as fh:
        next(fh, None)                              # the title line
        for line in fh:
            words = line.split("#")[0].split()
            if not words:
                continue
            if len(words) >= 4 and words[2:4] in (["xlo", "xhi"], ["ylo", "yhi"], ["zlo", "zhi"]):
                box["xyz".index(words[2][0])] = (float(words[0]), float(words[1]))
            elif len(words) == 6 and words[3:] == ["xy", "xz", "yz"]:
                if any(float(w) != 0.0 for w in words[:3]):
                    raise InputFileError("triclinic boxes are not supported; write the data file after `change_box all ortho`")
            elif words[0] in ("Atoms", "Velocities", "Masses"):
                current = words[0]
                seen.add(current)
            elif current and (words[0][0].isdigit() or words[0][0] == "-"):
                if current in pending:
                    pending[current].append(words)
                    if len(pending[current]) >= CSV_BLOCK:
                        convert(current)
            elif current and words[0][0].isalpha():
                current = None
    for name in pending:
        convert(name)
    if "Atoms" not in seen or any(b is None for b in box):
        raise InputFileError("not a LAMMPS data file with box bounds and an Atoms section")
    atoms = np.concatenate(blocks["Atoms"]) if blocks["Atoms"] else np.empty((0, 7))
    ids = _integer_ids(atoms[:, 0])
    order = np.argsort(ids)
    atoms, ids = atoms[order], ids[order]
    lo = np.array([b[0] for b in box])
    x = atoms[:, 4:7] - lo      # pdem boxes start at the origin
    v = np.zeros_like(x)
    omega = np.zeros_like(x)
    if "Velocities" in seen:
        vel = np.concatenate(blocks["Velocities"]) if blocks["Velocities"] else np.empty((0, 7))
        vel_ids = _integer_ids(vel[:, 0])
        where = np.minimum(np.searchsorted(ids, vel_ids), len(ids) - 1) if len(ids) else vel_ids
        if len(ids) == 0 or np.any(ids[where] != vel_ids):
            raise InputFileError("the Velocities section names ids that the Atoms section lacks")
        v[where] = vel[:, 1:4]
        omega[where] = vel[:, 4:7]
    size = np.array([b[1] - b[0] for b in box])
    return FileState(x, v, 0.5 * atoms[:, 2], omega, ids, density=atoms[:, 3].copy(), box=size)
