"""Scenes: TOML files validated on load into typed values plus derived quantities.

Every key is declared once in SCHEMA (type, default, allowed range, meaning);
validation, `pdem info`, and the README's scene reference all read it.
"""
import math
import os
import tomllib
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import tomli_w

from . import contact_law
from .errors import SceneError

REQUIRED = object()


@dataclass
class Key:
    kind: str                 # "float", "int", "bool", "str", "vec3", "floats"
    default: object
    doc: str
    check: object = None      # callable(value) -> None or "what is allowed"
    choices: tuple = ()


def _range(lo=None, hi=None, lo_open=False, hi_open=False):
    def check(v):
        bad = ((lo is not None and (v < lo or (lo_open and v == lo)))
               or (hi is not None and (v > hi or (hi_open and v == hi))))
        if bad:
            left = "(" if lo_open else "["
            right = ")" if hi_open else "]"
            return f"must be in {left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}{right}"
        return None
    return check


_positive = _range(0.0, None, lo_open=True)
_nonneg = _range(0.0, None)

SCHEMA = {
    "particles": {
        "arrangement": Key("str", "random", "how the start state is made: random packing, simple-cubic lattice, or read from `file`",
                           choices=("random", "lattice", "file")),
        "file": Key("str", None, "start state: .csv or .h5 (columns x,y,z,vx,vy,vz,radius[,id][,T: start temperature]) or a LAMMPS data file (atom style sphere); relative to the scene file"),
        "count": Key("int", None, "number of particles (give this or volume_fraction)", _range(1, None)),
        "volume_fraction": Key("float", None, "solid volume fraction phi (give this or count)", _range(0.0, 0.64, lo_open=True)),
        "diameter": Key("float", None, "particle diameter [m] (monodisperse), median diameter (lognormal)", _positive),
        "density": Key("float", None, "particle density rho_p [kg/m^3] (a LAMMPS data file may give it)", _positive),
        "size_distribution": Key("str", "monodisperse", "particle size distribution",
                                 choices=("monodisperse", "uniform", "lognormal", "discrete")),
        "min_diameter": Key("float", None, "smallest diameter [m] (uniform)", _positive),
        "max_diameter": Key("float", None, "largest diameter [m] (uniform)", _positive),
        "lognormal_sigma": Key("float", None, "standard deviation of ln(d) (lognormal; truncated at +-3 sigma)", _range(0.0, 1.0)),
        "diameters": Key("floats", None, "diameters [m] (discrete)"),
        "number_fractions": Key("floats", None, "number fraction of each of `diameters` (discrete; normalised)"),
        "seed": Key("int", 1, "random seed of the packing and the initial velocities", _range(0, 2**63 - 1)),
        "overlap_tolerance": Key("float", None, "largest initial overlap, as a fraction of the smaller diameter of the pair (and of the diameter against a wall): what a random packing is made to, and what a `file` state may hold (coincident or deeper-overlapping pairs are refused); default 1e-3 for a packing, 0.05 for a file (saved dense sheared states overlap more); at most integration.max_overlap", _range(1e-6, 0.5)),
        "velocity_fluctuation": Key("float", 0.0, "rms of random initial velocity components added to the profile [m/s]", _nonneg),
    },
    "box": {
        "boundary": Key("str", "lees_edwards", "lees_edwards (shear x, gradient y, vorticity z), periodic, or walls at y=0 and y=H",
                        choices=("lees_edwards", "periodic", "walls")),
        "size": Key("vec3", None, "edge lengths [Lx, Ly, Lz] in m (walls: Ly = H)"),
        "size_in_diameters": Key("vec3", None, "edge lengths in mean particle diameters, e.g. [15, 15, 15] for H/d = 15"),
    },
    "shear": {
        "rate": Key("float", None, "shear rate gamma [1/s] (walls: 2U/H)", _nonneg),
        "gdot_star": Key("float", None, "dimensionless shear rate gamma d^1.5 / sqrt(k_n/rho_p) (3.16)", _range(0.0, 1.0, lo_open=True)),
        "wall_velocity": Key("float", None, "walls: speed U [m/s]; bottom wall moves at -U, top at +U along x", _nonneg),
        "initial_profile": Key("bool", True, "start with the linear velocity profile vx = gamma (y - Ly/2)"),
    },
    "contact": {
        "stiffness": Key("float", None, "normal spring stiffness k_n [N/m] (or derive it from shear.gdot_star)", _positive),
        "restitution": Key("float", 0.9, "normal coefficient of restitution e", _range(contact_law.MIN_RESTITUTION, 1.0)),
        "friction": Key("float", 0.5, "Coulomb friction coefficient mu between particles", _nonneg),
        "wall_friction": Key("float", None, "Coulomb friction coefficient particle-wall (default: friction)", _nonneg),
        "tangential_stiffness_ratio": Key("float", 1.0, "k_t / k_n (the dissertation uses 1; 2/7 matches normal and tangential periods)", _nonneg),
        "tangential_damping_ratio": Key("float", 1.0, "eta_t / eta_n", _nonneg),
    },
    "integration": {
        "steps": Key("int", 10000, "number of DEM steps", _range(0, None)),
        "time_step": Key("float", None, "DEM step [s] (default t_contact / steps_per_contact)", _positive),
        "steps_per_contact": Key("float", 64.0, "steps per contact duration of the smallest pair (Table 3.5: 64)", _range(5.0, 1e6)),
        "neighbour_skin": Key("float", 0.1, "neighbour-list skin in mean diameters; the list is rebuilt when particles moved half of it", _range(0.0, 2.0, lo_open=True)),
        "max_overlap": Key("float", 0.5, "health guard: an overlap beyond this fraction of the smaller diameter of a pair (or of the diameter at a wall) stops the run", _range(0.0, 1.0, lo_open=True)),
    },
    "output": {
        "file": Key("str", "pdem_results.h5", "HDF5 results file (an XDMF file is written beside it)"),
        "series_interval": Key("int", 100, "steps between time-series samples", _range(1, None)),
        "snapshot_interval": Key("int", 0, "steps between particle snapshots (0: first and last step only)", _range(0, None)),
        "profile_bins": Key("int", 15, "bins across y of the mean x-velocity profile", _range(1, 10000)),
    },
    "checkpoint": {
        "interval": Key("int", 0, "DEM steps between checkpoints <output.file>.ckpt-<step>.h5 (0: none)", _range(0, None)),
        "wall_interval": Key("float", 0.0, "minutes of wall-clock time between checkpoints (0: none)", _nonneg),
        "keep": Key("int", 2, "how many of the newest checkpoints to keep", _range(1, None)),
    },
    "decomposition": {
        "axis": Key("str", "z", "slab axis; z (vorticity) keeps the Lees-Edwards images on each rank; y only without Lees-Edwards",
                    choices=("z", "x", "y")),
        "balance_interval": Key("int", 0, "steps between load-balancing moves of the slab faces (0: fixed equal slabs)", _range(0, None)),
        "balance_weight": Key("str", "count", "what the balance equalises: owned particles, their neighbour pairs, "
                              "or the compute time each rank measured since the last balance (uneven or shared cores; the slabs "
                              "then follow timings, the results differ only in round-off)",
                              choices=("count", "pairs", "time")),
        "ghost_transport": Key("str", "auto", "how the contact ghosts travel every step: auto (through a window shared by "
                               "the ranks of one node, MPI messages between nodes) or messages (MPI messages between all ranks)",
                               choices=("auto", "messages")),
        "snapshots": Key("str", "gathered", "gathered: one rank writes all particles in id order, as parts of at most 2^16 particles arrive from the ranks (however sparse the ids); per_rank: one file per rank joined by an HDF5 virtual dataset",
                         choices=("gathered", "per_rank")),
    },
    "thermal": {
        "model": Key("str", "none", "heat inside particles: none, lumped (uniform temperature), radial (shells), or auto (what `pdem advise` recommends for thermal.tolerance)",
                     choices=("none", "lumped", "radial", "auto")),
        "tolerance": Key("float", 0.01, "model = auto: the relative error the advised thermal model and shells may make (cooling sphere, sheared beds: jobs/bench/tradeoff.py)", _range(1e-6, 1.0)),
        "shells": Key("int", 16, "radial: number of spherical shells of equal thickness", _range(2, 1000)),
        "conductivity": Key("float", None, "particle thermal conductivity lambda_p [W/(m K)] (or from peclet with heat_capacity)", _positive),
        "heat_capacity": Key("float", None, "particle specific heat c_p [J/(kg K)] (or from peclet with conductivity)", _positive),
        "heat_transfer_coefficient": Key("float", None, "particle-fluid transfer coefficient alpha [W/(m^2 K)] (or from biot, or a nusselt correlation)", _nonneg),
        "peclet": Key("float", None, "Pe = (d/2)^2 gamma rho_p c_p / lambda_p (3.20)", _positive),
        "biot": Key("float", None, "Bi = alpha d / lambda_p (3.21, diameter based)", _nonneg),
        "nusselt": Key("str", "fixed", "alpha fixed (heat_transfer_coefficient or biot) or from Nu = alpha d / lambda_f: ranz_marshall or gunn (local volume fraction)",
                       choices=("fixed", "ranz_marshall", "gunn")),
        "fluid_conductivity": Key("float", None, "lambda_f [W/(m K)] for a nusselt correlation", _positive),
        "fluid_density": Key("float", None, "rho_f [kg/m^3] for a nusselt correlation", _positive),
        "fluid_viscosity": Key("float", None, "dynamic viscosity mu_f [Pa s] for a nusselt correlation", _positive),
        "fluid_heat_capacity": Key("float", None, "c_p,f [J/(kg K)] for a nusselt correlation", _positive),
        "slip_velocity": Key("float", None, "particle-fluid slip speed [m/s] for the Reynolds number of a nusselt correlation", _nonneg),
        "fluid_temperature": Key("float", None, "T_f [K] (default: mean of top and bottom temperature)", _range(0.0, None)),
        "initial_temperature": Key("float", None, "T_0 of every particle and shell [K] (default: T_f)", _range(0.0, None)),
        "initial_profile": Key("str", "uniform", "start temperatures: uniform (initial_temperature), or linear across y from bottom_temperature to top_temperature (between the held regions; the conduction profile, which shortens the transient of weakly cooled beds); a particle file's T column takes precedence",
                               choices=("uniform", "linear")),
        "top_temperature": Key("float", None, "T_top [K]: region A (sheared box) or the top wall", _range(0.0, None)),
        "bottom_temperature": Key("float", None, "T_bot [K]: region C (sheared box) or the bottom wall", _range(0.0, None)),
        "fixed_region_thickness": Key("float", 0.0, "sheared box: particles within this distance [m] of y = 0 and y = Ly are held at T_bot and T_top (Fig. 3.7); 0: none", _nonneg),
        "coupling_interval": Key("int", None, "DEM steps per thermal step (default from the thermal time scales and the contact coupling limit)", _range(1, None)),
    },
    "radiation": {
        "model": Key("str", "none", "radiative exchange between particles: none, view_factor (5.2.2-5.2.3; needs a thermal model), or auto (view_factor with the advised cutoff, points and intervals where radiation carries more than radiation.tolerance of the heat flux, else none)",
                     choices=("none", "view_factor", "auto")),
        "tolerance": Key("float", 0.01, "model = auto: the relative error of the total heat flux radiation may cause (left out, or from its knobs)", _range(1e-6, 1.0)),
        "emissivity": Key("float", 1.0, "grey-diffuse emissivity eps of the particles", _range(0.0, 1.0, lo_open=True)),
        "solid_angle": Key("str", "exact", "the unshadowed pair factor: exact (the two-sphere integral, radiation/exact.py, tabulated to 2e-7; reciprocal for any radius ratio) or fit (the dissertation's corrected solid angle 5.21-5.24: 1.2 % off for equal spheres, up to 30 % at radius ratio 10; to reproduce the thesis)",
                           choices=("fit", "exact")),
        "shadowing": Key("str", "points", "how nearer particles hide farther ones: points (the dissertation's N_p surface points judged from the emitter's centre, 5.10-5.20; against ray tracing 1.3 % mean and 7-9 % largest error per neighbour of a dense bed in units of the touching pair's factor, up to 22 % of a pair's factor behind a close blocker) or beams (radiation/beams.py: each pair's exchange a beam of lines from sphere to sphere, blocked by the nearer particles with the emitter's own size: 0.3 % and 1.7-3.3 %, within 2.5 % behind a close blocker; ~4x the view-factor time and 2.2x the radiation pairs, since partly seen far neighbours keep their share)",
                         choices=("beams", "points")),
        "beam_rays": Key("int", 64, "shadowing = beams: lines per beam (32, 64 or 128; beams weaker than a pair 3.5 d apart get half, beyond 7 d a quarter, at least 16); the lattice's blocked share errs by 1.2 / 0.9 / 0.6 % RMS of a beam",
                         lambda v: None if v in (32, 64, 128) else "one of 32, 64, 128"),
        "surface_points": Key("int", 400, "shadowing = points: N_p surface points per sphere (5.10-5.20)", _range(10, 100000)),
        "cutoff": Key("float", 3.0, "largest centre distance of exchanging pairs, in largest diameters (the halo follows)", _range(1.0, 20.0)),
        "update_interval": Key("int", 1, "thermal steps per update of the radiative heat rates", _range(1, None)),
        "view_factor_interval": Key("int", 10, "radiation updates per view-factor update (between them, rebuilt neighbour lists keep each pair's factor by particle ids)", _range(1, None)),
        "reflection": Key("str", "exact", "grey particles: exact (the radiosity of the pair network, conjugate gradients) or iterative (the dissertation's successive reflections, 5.28-5.32)",
                          choices=("exact", "iterative")),
        "radiosity_tolerance": Key("float", 1e-10, "reflection = exact: relative residual at which the radiosity solve stops", _range(1e-15, 0.1)),
        "reflection_tolerance": Key("float", 1e-3, "reflection = iterative: i_break of 5.32, bounces stop once one changes every heat rate by less than this fraction of the largest direct one", _range(1e-12, 1.0)),
        "wall_exchange": Key("bool", True, "walls at thermal.top/bottom_temperature radiate as black planes to the particles within the cutoff (F = 1/2 unshadowed)"),
        "periodic_exchange": Key("bool", True, "exchange across the periodic box faces (false: as the dissertation, 5.5)"),
    },
}


def _typed(key, spec, value):
    kind = spec.kind
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SceneError(key, value, "must be a number")
        value = float(value)
        if not math.isfinite(value):
            raise SceneError(key, value, "must be finite")
    elif kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            raise SceneError(key, value, "must be an integer")
    elif kind == "bool":
        if not isinstance(value, bool):
            raise SceneError(key, value, "must be true or false")
    elif kind == "str":
        if not isinstance(value, str):
            raise SceneError(key, value, "must be a string")
        if spec.choices and value not in spec.choices:
            raise SceneError(key, value, "choices are: " + ", ".join(spec.choices))
    elif kind in ("vec3", "floats"):
        if (not isinstance(value, list) or not value
                or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)):
            raise SceneError(key, value, "must be a list of numbers")
        if kind == "vec3" and len(value) != 3:
            raise SceneError(key, value, "must be a list of three numbers [x, y, z]")
        value = [float(v) for v in value]
        if any(not (v > 0 and math.isfinite(v)) for v in value):
            raise SceneError(key, value, "every entry must be positive and finite")
    if spec.check is not None:
        problem = spec.check(value)
        if problem:
            raise SceneError(key, value, problem)
    return value


def _name(text):
    """A section or key name as the user wrote it, quoted where it holds line breaks,
    control characters or outer blanks (the refusal must stay one readable line)."""
    return text if text and text.isprintable() and text == text.strip() else repr(text)


def parse_override(text):
    """`section.key=value` with the value parsed as TOML (a bare word is a string)."""
    if "=" not in text:
        raise SceneError(_name(text), text, "--set needs section.key=value")
    path, raw = text.split("=", 1)
    parts = path.strip().split(".")
    if len(parts) != 2 or not all(parts):
        raise SceneError(_name(path), raw, "--set needs section.key=value, e.g. contact.friction=0.3")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return parts[0], parts[1], value


@dataclass
class Scene:
    """Validated scene: `raw` as given (after overrides), sections with defaults, derived values."""
    raw: dict
    source_dir: str
    sections: dict = field(default_factory=dict)
    derived: SimpleNamespace = None
    initial_state: object = None   # pdem.particles.FileState read from particles.file
    diameters: object = None       # sizes drawn for a generated start state
    advice: dict = None            # model = "auto": the advice it applied (pdem.advise)

    def __getattr__(self, name):
        sections = self.__dict__.get("sections", {})
        if name in sections:
            return sections[name]
        raise AttributeError(name)

    def toml_text(self):
        return tomli_w.dumps(self.raw)


def load_scene(path=None, overrides=(), text=None, source_dir=None, comm=None):
    """Read, override, validate and derive. Raises SceneError with one-line messages.
    source_dir: where relative paths of a scene given as text lead (default: here).
    comm: the ranks that load this scene together (collective): its particle file is
    then scanned by their root alone (pdem.particles.StartFile)."""
    if text is None:
        try:
            with open(path, "rb") as fh:
                raw = tomllib.load(fh)
        except FileNotFoundError:
            raise SceneError("SCENE", path, "file not found") from None
        except tomllib.TOMLDecodeError as err:
            raise SceneError("SCENE", path, f"not valid TOML ({err})") from None
        except UnicodeDecodeError as err:     # tomllib decodes UTF-8 itself: not a TOMLDecodeError
            raise SceneError("SCENE", path, f"not valid TOML (not UTF-8 text: {err.reason} at byte {err.start})") from None
        except OSError as err:                # a folder, no permission: no traceback either
            raise SceneError("SCENE", path, f"cannot be read ({err.strerror or err})") from None
        source_dir = os.path.dirname(os.path.abspath(path))
    else:
        try:
            raw = tomllib.loads(text)
        except tomllib.TOMLDecodeError as err:
            raise SceneError("SCENE", "<embedded>", f"not valid TOML ({err})") from None
        source_dir = source_dir or os.getcwd()
    for item in overrides:
        section, key, value = parse_override(item)
        raw.setdefault(section, {})
        if not isinstance(raw[section], dict):
            raise SceneError(_name(section), raw[section], "must be a table [section]")
        raw[section][key] = value
    raw, advice = _resolve_auto(raw, source_dir, comm)
    scene = Scene(raw=raw, source_dir=source_dir, advice=advice)
    scene.sections = validate(raw)
    from .derive import derive   # late import: derive needs the particle readers
    try:
        # every value passed its range, but products of extreme ones (d = 1e300 m,
        # rate = 1e200 /s) overflow or vanish in the derived quantities: refused as a
        # scene error naming the extreme keys, not a traceback (numpy warnings raise
        # here too, so none is printed beside the one line)
        with np.errstate(over="raise", divide="raise", invalid="raise", under="ignore"):
            derive(scene, comm)
    except (OverflowError, ZeroDivisionError, FloatingPointError, ValueError) as err:
        extreme = _extreme_values(raw)
        if isinstance(err, ValueError) and "math domain" not in str(err) and not extreme:
            raise          # a ValueError from ordinary values is a bug: keep its traceback
        key, value = extreme[0] if extreme else (
            ("particles.file", raw.get("particles", {}).get("file")) if scene.particles.arrangement == "file"
            else ("SCENE", path or "<embedded>"))
        others = f" (also {', '.join(k for k, _ in extreme[1:])})" if len(extreme) > 1 else ""
        reason = ("overflow" if isinstance(err, OverflowError) or "overflow" in str(err)
                  else "division by zero" if isinstance(err, ZeroDivisionError) or "divide" in str(err)
                  else " ".join(str(err).split()))
        raise SceneError(key, value, f"out of range: the derived quantities{others} fail ({reason}); "
                         "give values of physical size in SI units") from None
    return scene


def _resolve_auto(raw, source_dir, comm=None):
    """model = "auto": the scene with the models (and the knobs it leaves open) that
    pdem.advise recommends for a provisional radial / view_factor scene, and that advice."""
    import copy
    thermal, radiation = raw.get("thermal", {}), raw.get("radiation", {})
    if not isinstance(thermal, dict) or not isinstance(radiation, dict):
        return raw, None
    if thermal.get("model") != "auto" and radiation.get("model") != "auto":
        return raw, None
    from .advise import advise
    provisional = copy.deepcopy(raw)
    if thermal.get("model") == "auto":
        provisional["thermal"]["model"] = "radial"
    if radiation.get("model") == "auto":
        provisional["radiation"]["model"] = "view_factor"
    draft = load_scene(text=tomli_w.dumps(provisional), source_dir=source_dir, comm=comm)
    tolerance = thermal.get("tolerance", radiation.get("tolerance", 0.01))
    advice = advise(draft, tolerance=float(tolerance))
    resolved = copy.deepcopy(raw)
    if thermal.get("model") == "auto":
        t = advice["thermal"]
        resolved["thermal"]["model"] = t["model"]
        if t["model"] == "radial":
            resolved["thermal"].setdefault("shells", t["shells"])
    if radiation.get("model") == "auto":
        r = advice["radiation"]
        resolved["radiation"]["model"] = r["model"]
        if r["model"] == "view_factor":
            for key in ("cutoff", "surface_points", "view_factor_interval", "update_interval"):
                resolved["radiation"].setdefault(key, r[key])
    return resolved, advice


def _extreme_values(raw):
    """(key, value) of the given numbers far outside any physical scale, |v| beyond [1e-30, 1e30]."""
    found = []
    for section, table in raw.items():
        for key, value in table.items():
            spec = SCHEMA.get(section, {}).get(key)
            if spec is None or spec.kind not in ("float", "vec3", "floats"):
                continue
            values = value if isinstance(value, list) else [value]
            if any(isinstance(v, (int, float)) and v != 0 and not 1e-30 <= abs(v) <= 1e30 for v in values):
                found.append((f"{section}.{key}", value))
    return found


def validate(raw):
    """Types, choices and ranges of every key; unknown sections and keys are refused."""
    for section, table in raw.items():
        if section not in SCHEMA:
            raise SceneError(_name(section), "[...]", "unknown section; sections are: " + ", ".join(SCHEMA))
        if not isinstance(table, dict):
            raise SceneError(section, table, "must be a table [section]")
        for key in table:
            if key not in SCHEMA[section]:
                raise SceneError(f"{section}.{_name(key)}", table[key],
                                 f"unknown key; keys of [{section}] are: " + ", ".join(SCHEMA[section]))
    sections = {}
    for section, keys in SCHEMA.items():
        table = raw.get(section, {})
        values = {}
        for key, spec in keys.items():
            full = f"{section}.{key}"
            if key in table:
                values[key] = _typed(full, spec, table[key])
            elif spec.default is REQUIRED:
                raise SceneError(full, None, "required: " + spec.doc)
            else:
                values[key] = spec.default
        sections[section] = SimpleNamespace(**values)
    return sections


def schema_markdown():
    """The scene-file reference, generated from SCHEMA (README.md embeds it)."""
    lines = []
    for section, keys in SCHEMA.items():
        lines.append(f"\n### [{section}]\n\n| key | type | default | meaning |\n|---|---|---|---|")
        for key, spec in keys.items():
            default = "required" if spec.default is REQUIRED else ("-" if spec.default is None else repr(spec.default))
            doc = spec.doc + (f" (choices: {', '.join(spec.choices)})" if spec.choices else "")
            lines.append(f"| `{key}` | {spec.kind} | {default} | {doc} |")
    return "\n".join(lines) + "\n"


def _update_readme(path):
    """Replace the generated scene reference in README.md."""
    text = open(path).read()
    head, rest = text.split("<!-- scene reference: generated by `python -m pdem.scene --readme` -->", 1)
    _, tail = rest.split("<!-- end of scene reference -->", 1)
    with open(path, "w") as fh:
        fh.write(head + "<!-- scene reference: generated by `python -m pdem.scene --readme` -->"
                 + schema_markdown() + "<!-- end of scene reference -->" + tail)


if __name__ == "__main__":
    import sys
    if sys.argv[1:] == ["--readme"]:
        _update_readme(os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "README.md"))
    else:
        print(schema_markdown())
