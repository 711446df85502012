"""Particle state (structure of arrays) and the readers of start-state files."""
import csv
import os

import numpy as np

from .errors import InputFileError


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
    except InputFileError:
        raise
    except (ValueError, KeyError, IndexError, OSError) as err:
        raise InputFileError(f"cannot read it ({err})") from None
    if len(state.radius) == 0:
        raise InputFileError("holds no particles")
    if np.any(~(state.radius > 0)):
        raise InputFileError("every radius must be positive")
    if state.ids is not None and len(np.unique(state.ids)) != len(state.ids):
        raise InputFileError("particle ids must be unique")
    if state.temperature is not None and np.any(~(state.temperature > 0) | ~np.isfinite(state.temperature)):
        raise InputFileError("every temperature T must be positive and finite [K]")
    return state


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
    ids = np.asarray(get("id"), dtype=np.int64) if has("id") else None
    temperature = np.asarray(get("T"), dtype=np.float64) if has("T") else None
    return FileState(x, v, np.asarray(get("radius"), dtype=np.float64), omega, ids, temperature=temperature)


def _read_csv(path):
    with open(path, newline="") as fh:
        rows = list(csv.reader(line for line in fh if line.strip() and not line.startswith("#")))
    header = [h.strip() for h in rows[0]]
    data = np.array([[float(v) for v in row] for row in rows[1:]], dtype=np.float64).reshape(-1, len(header))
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
    atoms = np.array([[float(w) for w in row[:7]] for row in sections["Atoms"]])
    ids = atoms[:, 0].astype(np.int64)
    order = np.argsort(ids)
    atoms, ids = atoms[order], ids[order]
    lo = np.array([b[0] for b in box])
    x = atoms[:, 4:7] - lo      # pdem boxes start at the origin
    v = np.zeros_like(x)
    omega = np.zeros_like(x)
    if "Velocities" in sections:
        vel = np.array([[float(w) for w in row[:7]] for row in sections["Velocities"]])
        where = np.searchsorted(ids, vel[:, 0].astype(np.int64))
        v[where] = vel[:, 1:4]
        omega[where] = vel[:, 4:7]
    size = np.array([b[1] - b[0] for b in box])
    return FileState(x, v, 0.5 * atoms[:, 2], omega, ids, density=atoms[:, 3], box=size)
