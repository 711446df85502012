"""Particle state (structure of arrays) and the readers of start-state files."""
import csv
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

    def temperatures_of(self, ids):
        """Start temperature of the particles with these ids (None if the file has none)."""
        if self.temperature is None:
            return None
        file_ids = self.ids if self.ids is not None else np.arange(len(self.radius))
        order = np.argsort(file_ids)
        return self.temperature[order[np.searchsorted(file_ids[order], ids)]]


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


def _listing(values, limit=5):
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
                             f"{_listing(_number(v) for v in raw[bad])}; renumber the particles, "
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
            raise InputFileError(f"particle ids must be unique; repeated: {_listing(unique[counts > 1])}")
    ids = state.ids if state.ids is not None else np.arange(n)
    for name, what in (("x", "position x,y,z"), ("v", "velocity vx,vy,vz"), ("omega", "spin wx,wy,wz")):
        value = getattr(state, name)
        if value is not None:
            bad = ~np.all(np.isfinite(value), axis=1)
            if bad.any():
                raise InputFileError(f"every {what} must be finite; not so for ids {_listing(ids[bad])}")
    bad = ~(np.isfinite(radius) & (radius > 0))
    if bad.any():
        raise InputFileError(f"every radius must be positive and finite; not so for ids {_listing(ids[bad])}")
    if state.density is not None:
        bad = ~(np.isfinite(state.density) & (state.density > 0))
        if bad.any():
            raise InputFileError(f"every density must be positive and finite; not so for ids {_listing(ids[bad])}")
    if state.temperature is not None:
        bad = ~(np.isfinite(state.temperature) & (state.temperature > 0))
        if bad.any():
            raise InputFileError(f"every temperature T must be positive and finite [K]; not so for ids {_listing(ids[bad])}")
    if state.box is not None:
        if np.shape(state.box) != (3,) or not np.all(np.isfinite(state.box) & (np.asarray(state.box) > 0)):
            raise InputFileError(f"the box must have three positive finite edges, got {list(np.ravel(state.box))}")


def check_placement(state, box, walls, tolerance, lees_edwards=False):
    """None, or why the particles of a start state cannot start in this box: centres
    outside the walls (or overlapping one by more than `tolerance` of the diameter),
    more than a box length outside a periodic box, or pairs overlapping by more than
    `tolerance` of the smaller diameter (coincident ones included). Pairs are found
    with scipy's cKDTree, periodic along the periodic axes (for walls not along y)."""
    from scipy.spatial import cKDTree
    box = np.asarray(box, dtype=np.float64)
    x, radius = np.asarray(state.x, dtype=np.float64), np.asarray(state.radius, dtype=np.float64)
    n = len(radius)
    ids = state.ids if state.ids is not None else np.arange(n)
    periodic = np.array([True, not walls, True])
    # a results file is wrapped only at rebuilds; farther out is an other origin or junk
    # (and the wrap x - L floor(x/L) loses the position far out)
    far = np.any(periodic & ((x < -box) | (x >= 2 * box)), axis=1)
    if far.any():
        return (f"particles with ids {_listing(ids[far])} lie more than one box length outside the periodic box "
                f"{[float(v) for v in box]} m (pdem boxes start at the origin); shift the positions or fix box.size")
    if walls:
        y, gap, height = x[:, 1], tolerance * 2 * radius, box[1]
        out = (y < 0) | (y > height) | (y - radius < -gap) | (y + radius > height + gap)
        if out.any():
            return (f"particles with ids {_listing(ids[out])} lie outside the walls at y = 0 and y = H = {height:.6g} m "
                    f"or overlap one by more than particles.overlap_tolerance = {tolerance:g} of their diameter; "
                    "move them between the walls, enlarge box.size, or raise particles.overlap_tolerance")
    wrapped = x.copy()
    for axis in np.flatnonzero(periodic):
        wrapped[:, axis] = np.mod(wrapped[:, axis], box[axis])
        wrapped[wrapped[:, axis] >= box[axis], axis] = 0.0     # -tiny mod L rounds to L
    tree = cKDTree(wrapped, boxsize=np.where(periodic, box, 0.0))
    pairs = tree.query_pairs(2.0 * radius.max(), output_type="ndarray")
    if len(pairs) == 0:
        return None
    i, j = pairs[:, 0], pairs[:, 1]
    delta = wrapped[i] - wrapped[j]
    delta -= periodic * np.rint(delta / box) * box          # nearest image (edges >= 2 d_max)
    overlap = (radius[i] + radius[j] - np.sqrt(np.sum(delta ** 2, axis=1))) / (2 * np.minimum(radius[i], radius[j]))
    bad = np.flatnonzero(overlap > tolerance)
    if len(bad) == 0:
        return None
    bad = bad[np.argsort(-overlap[bad], kind="stable")]
    def pair(k):
        a, b = sorted((int(ids[i[k]]), int(ids[j[k]])))
        same = np.array_equal(wrapped[i[k]], wrapped[j[k]]) or not np.any(delta[k])
        return f"{a} and {b} ({'coincident' if same else f'{overlap[k]:.3g}'})"
    hint = ""
    if lees_edwards and np.mean(np.abs(wrapped[i[bad], 1] - wrapped[j[bad], 1]) > 0.5 * box[1]) > 0.5:
        hint = (" (most of them meet across the y faces: a Lees-Edwards state saved at a strain is read "
                "with a zero image offset, so its images no longer match)")
    return (f"{len(bad)} pair(s) of particles overlap by more than particles.overlap_tolerance = {tolerance:g} "
            f"of the smaller diameter{hint}; ids (overlap / d): {_listing([pair(k) for k in bad])}; "
            "move them apart (or remove duplicates), or raise particles.overlap_tolerance")


_COLUMNS = ("x", "y", "z", "vx", "vy", "vz", "radius")


def _columns_to_state(get, has):
    missing = [c for c in _COLUMNS if not has(c)]
    if missing:
        raise InputFileError(f"missing columns {missing}; needed: x,y,z,vx,vy,vz,radius (optional id, T)")
    x = np.column_stack([get("x"), get("y"), get("z")]).astype(np.float64)
    v = np.column_stack([get("vx"), get("vy"), get("vz")]).astype(np.float64)
    omega = None
    if has("wx") and has("wy") and has("wz"):
        omega = np.column_stack([get("wx"), get("wy"), get("wz")]).astype(np.float64)
    ids = np.asarray(get("id")) if has("id") else None       # checked, then int64: _integer_ids
    temperature = np.asarray(get("T"), dtype=np.float64) if has("T") else None
    return FileState(x, v, np.asarray(get("radius"), dtype=np.float64), omega, ids, temperature=temperature)


def _read_csv(path):
    # utf-8-sig: a byte-order mark must not hide the first column name
    with open(path, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.reader(line for line in fh if line.strip() and not line.startswith("#")))
    if not rows:
        raise InputFileError("is empty; it needs a header line x,y,z,vx,vy,vz,radius (optional id, T) and a line per particle")
    header = [h.strip() for h in rows[0]]
    repeated = sorted({h for h in header if header.count(h) > 1})
    if repeated:
        raise InputFileError(f"repeated columns {repeated} in the header line")
    data = np.empty((len(rows) - 1, len(header)), dtype=np.float64)
    for k, row in enumerate(rows[1:]):
        # every row exactly as long as the header (a reshape would shift short rows silently)
        if len(row) != len(header):
            raise InputFileError(f"data line {k + 1} has {len(row)} values, the header line {len(header)} columns")
        try:
            data[k] = [float(v) for v in row]
        except ValueError:
            text = ",".join(row)
            raise InputFileError(f"data line {k + 1} holds a value that is not a number: {text[:60]!r}") from None
    index = {name: k for k, name in enumerate(header)}
    return _columns_to_state(lambda c: data[:, index[c]], lambda c: c in index)


def _read_hdf5(path):
    import h5py
    with h5py.File(path, "r") as f:
        if "snapshots" in f:      # a pdem results file: start from its last snapshot
            last = f["snapshots"][max(f["snapshots"], key=int)]
            return FileState(last["x"][()], last["v"][()], last["radius"][()],
                             last["omega"][()], last["id"][()],
                             temperature=last["T_vol"][()] if "T_vol" in last else None)
        return _columns_to_state(lambda c: f[c][()], lambda c: c in f)


def _read_lammps_data(path):
    """LAMMPS data file, atom style sphere: id type diameter density x y z [ix iy iz]."""
    with open(path) as fh:
        lines = [line.split("#")[0].rstrip() for line in fh]
    box = [None, None, None]
    sections, current = {}, None
    for line in lines[1:]:
        words = line.split()
        if not words:
            continue
        if len(words) >= 4 and words[2:4] in (["xlo", "xhi"], ["ylo", "yhi"], ["zlo", "zhi"]):
            box["xyz".index(words[2][0])] = (float(words[0]), float(words[1]))
        elif len(words) == 6 and words[3:] == ["xy", "xz", "yz"]:
            if any(float(w) != 0.0 for w in words[:3]):
                raise InputFileError("triclinic boxes are not supported; write the data file after `change_box all ortho`")
        elif words[0] in ("Atoms", "Velocities", "Masses"):
            current = words[0]
            sections[current] = []
        elif current and words[0][0].isdigit() or (current and words[0][0] == "-"):
            sections[current].append(words)
        elif current and words[0][0].isalpha():
            current = None
    if "Atoms" not in sections or any(b is None for b in box):
        raise InputFileError("not a LAMMPS data file with box bounds and an Atoms section")
    for name in ("Atoms", "Velocities"):
        if any(len(row) < 7 for row in sections.get(name, ())):
            raise InputFileError(f"every {name} line needs 7 values ("
                                 + ("id type diameter density x y z: atom style sphere)" if name == "Atoms" else "id vx vy vz wx wy wz)"))
    atoms = np.array([[float(w) for w in row[:7]] for row in sections["Atoms"]]).reshape(-1, 7)
    ids = _integer_ids(atoms[:, 0])
    order = np.argsort(ids)
    atoms, ids = atoms[order], ids[order]
    lo = np.array([b[0] for b in box])
    x = atoms[:, 4:7] - lo      # pdem boxes start at the origin
    v = np.zeros_like(x)
    omega = np.zeros_like(x)
    if "Velocities" in sections:
        vel = np.array([[float(w) for w in row[:7]] for row in sections["Velocities"]]).reshape(-1, 7)
        vel_ids = _integer_ids(vel[:, 0])
        where = np.minimum(np.searchsorted(ids, vel_ids), len(ids) - 1) if len(ids) else vel_ids
        if len(ids) == 0 or np.any(ids[where] != vel_ids):
            raise InputFileError("the Velocities section names ids that the Atoms section lacks")
        v[where] = vel[:, 1:4]
        omega[where] = vel[:, 4:7]
    size = np.array([b[1] - b[0] for b in box])
    return FileState(x, v, 0.5 * atoms[:, 2], omega, ids, density=atoms[:, 3], box=size)
