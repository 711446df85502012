"""Property-based fuzzing of everything a user hands pdem: scene files (mutated from a
valid one, TOML-ish text, binary junk), `--set` values and particle files. Whatever
the input, `pdem validate` (and, for cheap cases, `pdem run` with two steps) returns 0,
or 2 with exactly one line on stderr starting with "pdem:" (a run may also stop with
1 and one line); it never raises, prints no traceback and no warning, and a refused
run writes no results file nor .partial."""
import contextlib
import io
import os
import tempfile
import traceback
import warnings

import pytest
import tomli_w
from hypothesis import HealthCheck, assume, event, given, settings, strategies as st
from hypothesis.errors import InvalidArgument

from pdem.cli import main
from pdem.scene import SCHEMA

# PDEM_FUZZ_EXAMPLES=5000 python -m pytest tests/test_fuzz.py: a longer hunt (runs scale by 1/6);
# the suite draws the same examples every time (CI must not fail by the luck of a draw),
# PDEM_FUZZ_RANDOM=1 draws new ones
EXAMPLES = int(os.environ.get("PDEM_FUZZ_EXAMPLES", "120"))
FIXED = not os.environ.get("PDEM_FUZZ_RANDOM")
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow],
                derandomize=FIXED)
FEW = settings(max_examples=max(1, EXAMPLES // 6), deadline=None, suppress_health_check=[HealthCheck.too_slow],
               derandomize=FIXED)

# a valid small periodic box: about 120 spheres (the box follows the diameter, so no
# mutation of one number makes millions of particles)
BASE = {
    "particles": {"diameter": 1e-3, "density": 2500.0, "volume_fraction": 0.3, "seed": 3},
    "box": {"boundary": "periodic", "size_in_diameters": [5.0, 5.0, 5.0]},
    "contact": {"stiffness": 2.5, "friction": 0.3},
    "integration": {"steps": 2},
    "output": {"series_interval": 1},
}

KEYS = [(section, key) for section, keys in SCHEMA.items() for key in keys]
CHOICES = sorted({c for keys in SCHEMA.values() for spec in keys.values() for c in spec.choices})
SPECIAL_FLOATS = [0.0, -0.0, -1.0, 1e-300, 1e300, 5e-324, 1.7976931348623157e308, float("nan"), float("inf"),
                  float("-inf"), 1e-3, 0.64, 0.9, 1e30, 1e-30]
SPECIAL_INTS = [0, -1, 1, 2, 2**31, 2**32, 2**53 + 1, 2**63 - 1, -2**63, 2**64, 10**30]

text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
floats = st.one_of(st.sampled_from(SPECIAL_FLOATS), st.floats(allow_nan=True, allow_infinity=True),
                   st.floats(-2.0, 2.0))
# ints: small, or beyond 2**31 (counts in between would allocate gigabytes, validly)
ints = st.one_of(st.integers(-5, 3000), st.sampled_from(SPECIAL_INTS), st.integers(2**31, 2**70))
edges = st.one_of(st.floats(0.5, 40.0), st.sampled_from([0.0, -1.0, 1e-300, 1e300, float("nan"), float("inf")]))
scalars = st.one_of(st.booleans(), ints, floats, text, st.sampled_from(CHOICES))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                       st.dictionaries(text, inner, max_size=3)), max_leaves=6)


def value_for(section, key):
    """Values aimed at one key: its own kind (often out of range) or any other."""
    spec = SCHEMA[section][key]
    own = {"float": floats, "int": ints, "bool": st.booleans(), "str": st.one_of(st.sampled_from(spec.choices or CHOICES), text),
           "vec3": st.lists(edges, min_size=0, max_size=4), "floats": st.lists(floats, max_size=4)}[spec.kind]
    if (section, key) == ("box", "size"):
        own = st.lists(st.one_of(st.floats(1e-4, 0.04), edges), max_size=4)
    return st.one_of(own, own, values)


def _numbers(value):
    values = value if isinstance(value, list) else [value]
    return [float(v) for v in values if isinstance(v, (int, float)) and not isinstance(v, bool)]


def too_many_particles(tables):
    """True when the scene may ask for 1e6 to 2**32 generated particles: valid, but
    validate would allocate up to gigabytes of sizes (fewer or more are cheap: more
    are refused before anything is drawn). A bound from the smallest diameter at phi = 0.64."""
    p, b = tables.get("particles"), tables.get("box")
    if not isinstance(p, dict) or not isinstance(b, dict):
        return False
    sizes = [v for key in ("diameter", "min_diameter", "max_diameter", "diameters") for v in _numbers(p.get(key))
             if 0 < v < float("inf")]
    if not sizes:
        return False
    d = min(sizes)
    edges = _numbers(b.get("size")) or [e * max(sizes) for e in _numbers(b.get("size_in_diameters"))]
    if len(edges) != 3 or not all(0 < e < float("inf") for e in edges):
        return False
    if not 1e-100 < d < 1e100 or max(edges) > 1e100:       # cubes of these overflow; the scene is refused anyway
        return False
    n = 0.64 * edges[0] * edges[1] * edges[2] / (0.5236 * d ** 3)
    return 1e6 < n < 2.0 ** 32


@st.composite
def mutation(draw):
    kind = draw(st.sampled_from(["set", "set", "set", "unknown_key", "unknown_section", "delete_key",
                                 "delete_section", "not_a_table", "nested"]))
    if kind == "set":
        section, key = draw(st.sampled_from(KEYS))
        return kind, section, key, draw(value_for(section, key))
    if kind == "unknown_key":
        return kind, draw(st.sampled_from(list(SCHEMA))), draw(text), draw(values)
    if kind == "unknown_section":
        return kind, draw(text), draw(text), draw(values)
    if kind in ("delete_key", "delete_section"):
        section, key = draw(st.sampled_from(KEYS))
        return kind, section, key, None
    if kind == "not_a_table":
        return kind, draw(st.sampled_from(list(SCHEMA))), None, draw(scalars)
    section, key = draw(st.sampled_from(KEYS))
    return kind, section, key, draw(st.dictionaries(text, values, min_size=0, max_size=2))


def mutated(mutations):
    scene = {section: dict(table) for section, table in BASE.items()}
    for kind, section, key, value in mutations:
        if kind in ("set", "unknown_key", "unknown_section", "nested"):
            table = scene.setdefault(section, {})
            if not isinstance(table, dict):
                table = scene[section] = {}
            table[key] = value
        elif kind == "delete_key":
            if isinstance(scene.get(section), dict):
                scene[section].pop(key, None)
        elif kind == "delete_section":
            scene.pop(section, None)
        else:
            scene[section] = value
    return scene


def invoke(argv):
    """pdem.cli.main in this process: (status, stdout, stderr, warnings); fails the test
    on any exception (a traceback is a bug whatever the input)."""
    out, err = io.StringIO(), io.StringIO()
    with warnings.catch_warnings(record=True) as caught, contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        warnings.simplefilter("always")
        try:
            code = main(argv)
        except SystemExit as stop:       # argparse: never expected, our argv is well formed
            pytest.fail(f"SystemExit({stop.code}) for {argv!r}: {err.getvalue()}")
        except BaseException:
            pytest.fail(f"pdem raised for {argv!r}:\n{traceback.format_exc()}")
    return code, out.getvalue(), err.getvalue(), [f"{w.category.__name__}: {w.message}" for w in caught]


def assert_clean(argv, folder=None, run=False):
    """The property. `folder`: where a run's results would go (must stay empty on refusal)."""
    code, stdout, stderr, caught = invoke(argv)
    try:
        event(f"{argv[0]}: exit {code}")     # --hypothesis-show-statistics shows the mix
    except InvalidArgument:                  # a plain test, outside @given
        pass
    assert not caught, (argv, caught)
    assert "Traceback" not in stderr, (argv, stderr)
    lines = stderr.splitlines()
    if code == 0:
        assert stderr == "", (argv, stderr)
    elif code == 2 or (run and code == 1):
        assert len(lines) == 1 and lines[0].startswith("pdem:"), (argv, stderr)
        if code == 2 and folder is not None:
            assert os.listdir(folder) == [], (argv, stderr, os.listdir(folder))
    else:
        pytest.fail(f"exit {code} for {argv!r}: {stderr}")
    return code


def write_toml(path, tables):
    try:
        text = tomli_w.dumps(tables)
    except (TypeError, ValueError):      # nothing TOML can hold (e.g. an empty key path)
        assume(False)
    path.write_text(text, encoding="utf-8")


# --- (1) scene files

@FUZZ
@given(st.lists(mutation(), min_size=1, max_size=4))
def test_mutated_scene_files(mutations):
    tables = mutated(mutations)
    assume(not too_many_particles(tables))
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "scene.toml")
        write_toml(_Path(path), tables)
        assert_clean(["validate", path])


TOMLISH = st.sampled_from(["[particles]", "[box", "]]", "[[contact]]", "a = 1", "diameter = ", "= 3", "'x'", '"""',
                           "count = 1e999", "steps = 0x10", "x = nan", "y = -inf", "z = 1979-05-27", "{a = 1}",
                           "size = [1, 2", "key.dotted = 2", "\n", "#", "\\u0000", "\x00", "\t", "volume_fraction = 0.3",
                           "boundary = \"walls\"", "[thermal]", "model = 'radial'", "[[particles]]"])


@FUZZ
@given(st.one_of(st.lists(st.one_of(TOMLISH, text), max_size=12).map("\n".join),
                 st.lists(st.one_of(TOMLISH, text), max_size=12).map(" ".join)),
       st.booleans())
def test_toml_ish_text(body, with_base):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "scene.toml")
        head = tomli_w.dumps(BASE) + "\n" if with_base else ""
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(head + body)
        assert_clean(["validate", path])


@FUZZ
@given(st.binary(max_size=200))
def test_binary_junk_as_scene(junk):
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "scene.toml")
        with open(path, "wb") as fh:
            fh.write(junk)
        assert_clean(["validate", path])


# --- (2) --set values

SET_VALUES = st.one_of(
    st.sampled_from(["", " ", "1", "-1", "0.5", "1e999", "nan", "inf", "-inf", "true", "'walls'", "walls", '"',
                     "[1, 2, 3]", "[1, 2", "[]", "{a = 1}", "{}", "1979-05-27", "0x10", "1_000", "9" * 40,
                     "[[1]]", "'''x'''", "[true]", "[1, 'a']", "lumped", "view_factor", "file", "1\n[box]",
                     "3 # comment", "=", "a=b"]),
    text, ints.map(str), floats.map(repr),
)


@st.composite
def set_argument(draw):
    form = draw(st.sampled_from(["known", "known", "known", "unknown", "junk"]))
    if form == "known":
        section, key = draw(st.sampled_from(KEYS))
        return f"{section}.{key}={draw(SET_VALUES)}"
    if form == "unknown":
        return f"{draw(st.one_of(text, st.sampled_from(list(SCHEMA))))}.{draw(text)}={draw(SET_VALUES)}"
    return draw(text)


def _base_scene(tmp):
    path = os.path.join(tmp, "scene.toml")
    write_toml(_Path(path), BASE)
    return path


@FUZZ
@given(st.lists(set_argument(), min_size=1, max_size=4))
def test_set_values(arguments):
    with tempfile.TemporaryDirectory() as tmp:
        assert_clean(["validate", _base_scene(tmp)] + [f"--set={a}" for a in arguments])


# what a two-step run can afford to try: bundles of settings that belong together, on
# the small base scene
THERMAL_SETS = ["thermal.conductivity=1.0", "thermal.heat_capacity=800.0", "thermal.fluid_temperature=300.0"]
CHEAP_SETS = st.sampled_from([
    ["box.boundary=walls", "shear.rate=10.0"], ["box.boundary=lees_edwards", "shear.rate=10.0"],
    ["box.boundary=lees_edwards", "shear.gdot_star=0.01", "contact.stiffness=nan"], ["shear.initial_profile=false"],
    ["particles.arrangement=lattice"], ["particles.lognormal_sigma=0.2", "particles.size_distribution=lognormal"],
    ["particles.volume_fraction=0.5"], ["particles.volume_fraction=0.05"],
    ["particles.count=40", "particles.volume_fraction=nan"],
    ["thermal.model=lumped", *THERMAL_SETS], ["thermal.model=radial", "thermal.shells=3", *THERMAL_SETS],
    ["thermal.model=lumped", *THERMAL_SETS, "thermal.biot=1.0", "radiation.model=view_factor",
     "radiation.surface_points=20"],
    ["thermal.model=lumped", *THERMAL_SETS, "radiation.model=view_factor", "radiation.reflection=iterative",
     "radiation.emissivity=0.5", "radiation.surface_points=20"],
    ["decomposition.balance_interval=1"], ["decomposition.snapshots=per_rank"], ["contact.friction=0.0"],
    ["contact.restitution=0.5"], ["integration.time_step=1e-5"], ["integration.steps_per_contact=5.0"],
    ["output.snapshot_interval=1"], ["output.profile_bins=1"], ["particles.velocity_fluctuation=0.05"],
    ["box.size_in_diameters=[3, 3, 3]"], ["box.size_in_diameters=[2.3, 12, 4]"], ["particles.overlap_tolerance=0.1"],
])


def _without_nan(sets):
    """'key=nan' in a bundle removes that key (a float NaN is refused; this is how --set cannot delete)."""
    return [a for a in sets if not a.endswith("=nan")]


@FEW
@given(st.lists(CHEAP_SETS, min_size=1, max_size=3).map(lambda bundles: [a for b in bundles for a in b]))
def test_set_values_then_run(arguments):
    with tempfile.TemporaryDirectory() as tmp:
        tables = {section: dict(table) for section, table in BASE.items()}
        for a in arguments:           # keys a bundle removes
            if a.endswith("=nan"):
                section, key = a[:-4].split(".")
                tables[section].pop(key, None)
        path = os.path.join(tmp, "scene.toml")
        write_toml(_Path(path), tables)
        sets = [f"--set={a}" for a in _without_nan(arguments)]
        if assert_clean(["validate", path] + sets) == 0:
            folder = os.path.join(tmp, "out")
            os.mkdir(folder)
            assert_clean(["run", path, "--steps", "2", "--out", os.path.join(folder, "r.h5")] + sets,
                         folder=folder, run=True)


# --- (3) particle files

COLUMN_NAMES = ["id", "x", "y", "z", "vx", "vy", "vz", "radius", "T", "wx", "wy", "wz"]
REQUIRED = ["x", "y", "z", "vx", "vy", "vz", "radius"]
JUNK_NUMBERS = st.sampled_from(["nan", "inf", "-inf", "", " ", "abc", "1e999", "-0", "0x10", "1_0", "1e-400",
                                "2147483648", "2147483647", "-1", "9" * 30, "1.5", "\"1\"", "'", ";"])


@st.composite
def header(draw):
    form = draw(st.sampled_from(["full", "full", "full", "subset", "junk"]))
    if form == "full":
        names = REQUIRED + draw(st.lists(st.sampled_from(["id", "T", "wx", "wy", "wz"]), unique=True, max_size=5))
        return draw(st.permutations(names))
    if form == "subset":
        return draw(st.lists(st.sampled_from(COLUMN_NAMES), max_size=10))
    return draw(st.lists(st.one_of(text.filter(lambda s: "," not in s and "\n" not in s and "\r" not in s),
                                   st.sampled_from(COLUMN_NAMES)), max_size=9))


def cell(name, row, junk, first_id=0):
    """A value for a column of data line `row`: plausible for it, or (junk) anything."""
    plausible = {
        "id": st.just(str(first_id + row)), "T": st.floats(1.0, 2000.0).map(repr),
        "radius": st.sampled_from(["0.0005", "0.0004", "0.0006", "5e-4"]),
        "x": st.floats(0.0, 0.01).map(repr), "y": st.floats(0.0, 0.01).map(repr), "z": st.floats(0.0, 0.01).map(repr),
    }.get(name, st.floats(-1.0, 1.0).map(repr))
    if not junk:
        return plausible
    return st.one_of(JUNK_NUMBERS, floats.map(repr), ints.map(str), text.map(lambda s: s.replace(",", "")))


@st.composite
def particle_file(draw, wild=True):
    """CSV text: a header and rows (wild: junk cells, ragged rows, duplicated rows, comments)."""
    if wild and draw(st.integers(0, 15)) == 0:
        return draw(st.sampled_from(["", "\n", "# only a comment\n", ",,,\n", "\ufeffx,y,z\n"]))
    names = draw(header()) if wild else list(draw(st.permutations(REQUIRED + ["id"])))
    junk_rate = draw(st.sampled_from([0, 0, 0.05, 0.3])) if wild else 0
    first_id = draw(st.sampled_from([0, 1, 1000, 2**31 - 20]))      # the largest ids reach 2**31 - 11
    rows = []
    for k in range(draw(st.integers(0, 10))):
        row = [draw(cell(name, k, junk_rate and draw(st.floats(0, 1)) < junk_rate, first_id)) for name in names]
        if wild and draw(st.integers(0, 12)) == 0:
            row = row[:-1] if draw(st.booleans()) else row + ["0"]
        rows.append(row)
    if rows and draw(st.integers(0, 4)) == 0:          # a coincident particle (a copied row)
        copy = list(draw(st.sampled_from(rows)))
        if "id" in names and len(copy) > names.index("id") and draw(st.booleans()):
            copy[names.index("id")] = str(first_id + len(rows))         # under a new id
        rows.append(copy)
    lines = [",".join(names)] + [",".join(row) for row in rows]
    if wild and draw(st.integers(0, 8)) == 0:
        lines.insert(draw(st.integers(0, len(lines))), draw(st.sampled_from(["# comment", "", "   "])))
    return "\n".join(lines) + "\n"


def _file_scene(tmp, boundary, tolerance=None):
    extra = {"overlap_tolerance": tolerance} if tolerance is not None else {}
    tables = {"particles": {"arrangement": "file", "file": "state.csv", "density": 2500.0, **extra},
              "box": {"boundary": boundary, "size": [0.01, 0.01, 0.01]},
              "contact": {"stiffness": 1000.0}, "integration": {"steps": 2}, "output": {"series_interval": 1}}
    if boundary != "periodic":
        tables["shear"] = {"rate": 1.0}
    path = os.path.join(tmp, "scene.toml")
    write_toml(_Path(path), tables)
    return path


@FUZZ
@given(st.one_of(particle_file(), st.binary(max_size=120)), st.sampled_from(["periodic", "lees_edwards", "walls"]))
def test_particle_files(content, boundary):
    with tempfile.TemporaryDirectory() as tmp:
        mode, encoding = ("wb", None) if isinstance(content, bytes) else ("w", "utf-8")
        with open(os.path.join(tmp, "state.csv"), mode, encoding=encoding) as fh:
            fh.write(content)
        assert_clean(["validate", _file_scene(tmp, boundary)])


@FEW
@given(particle_file(wild=False), st.sampled_from(["periodic", "lees_edwards", "walls"]),
       st.sampled_from([None, 0.15]))
def test_particle_files_then_run(content, boundary, tolerance):
    with tempfile.TemporaryDirectory() as tmp:
        with open(os.path.join(tmp, "state.csv"), "w", encoding="utf-8") as fh:
            fh.write(content)
        scene = _file_scene(tmp, boundary, tolerance)
        folder = os.path.join(tmp, "out")
        os.mkdir(folder)
        assert_clean(["run", scene, "--steps", "2", "--out", os.path.join(folder, "r.h5")], folder=folder, run=True)


class _Path(str):
    """A str path with write_text (the helpers take plain paths)."""

    def write_text(self, text, encoding="utf-8"):
        with open(self, "w", encoding=encoding) as fh:
            fh.write(text)


LAMMPS_LINES = st.one_of(
    st.sampled_from(["LAMMPS data file", "", "3 atoms", "1 atom types", "0.0 0.01 xlo xhi", "0.0 0.01 ylo yhi",
                     "0.0 0.01 zlo zhi", "0.01 0.0 xlo xhi", "0 0 0 xy xz yz", "0.1 0 0 xy xz yz", "Atoms # sphere",
                     "Atoms", "Velocities", "Masses", "1 1.0", "1 1 0.001 2500 0.002 0.002 0.002 0 0 0",
                     "2 1 0.001 2500 0.005 0.005 0.005", "2 1 0.001 2500 0.002 0.002 0.002", "-1 1 0.001 2500 1 1 1",
                     "2147483648 1 0.001 2500 0.007 0.007 0.007", "3 1 0 2500 0.008 0.002 0.002", "1 0.1 0 0 0 0 0",
                     "7 0.1 0 0 0 0 0", "1 0.1 0 0", "1 1 nan 2500 0.003 0.003 0.003", "1e400 1 0.001 2500 0 0 0",
                     "4 1 0.001 -5 0.004 0.006 0.008", "# comment", "Bonds"]),
    text)


LAMMPS_HEAD = ["LAMMPS data file via write_data", "", "0.0 0.01 xlo xhi", "0.0 0.01 ylo yhi", "0.0 0.01 zlo zhi", "",
               "Atoms # sphere", ""]


@FUZZ
@given(st.lists(LAMMPS_LINES, max_size=14), st.booleans())
def test_lammps_data_files(lines, with_head):
    with tempfile.TemporaryDirectory() as tmp:
        with open(os.path.join(tmp, "state.data"), "w", encoding="utf-8") as fh:
            fh.write("\n".join((LAMMPS_HEAD if with_head else []) + lines) + "\n")
        tables = {"particles": {"arrangement": "file", "file": "state.data"}, "contact": {"stiffness": 1000.0},
                  "box": {"boundary": "periodic"}}
        path = os.path.join(tmp, "scene.toml")
        write_toml(_Path(path), tables)
        assert_clean(["validate", path])


# --- what fuzzing found, kept as plain cases

@pytest.mark.parametrize("argv_tail", [
    ["--set=particles.diameter=1e300"],                         # d ** 3 overflowed (OverflowError)
    ["--set=shear.rate=1e300"],                                 # rate ** 2 overflowed
    ["--set=particles.diameter=1e-300"],                        # the box volume vanished (ZeroDivisionError)
    ["--set=particles.\r=1"],                                   # a key with a line break: two lines on stderr
    ["--set=\nparticles.count=1"],
])
def test_found_by_fuzzing_set(argv_tail):
    with tempfile.TemporaryDirectory() as tmp:
        assert assert_clean(["validate", _base_scene(tmp)] + argv_tail) == 2


def test_found_by_fuzzing_scene_files():
    with tempfile.TemporaryDirectory() as tmp:
        junk = os.path.join(tmp, "junk.toml")
        with open(junk, "wb") as fh:
            fh.write(b"\xff\xfe[particles]\n")                # not UTF-8: UnicodeDecodeError, not a TOMLDecodeError
        assert assert_clean(["validate", junk]) == 2
        assert assert_clean(["validate", tmp]) == 2            # a folder: IsADirectoryError
