"""Reading results files: `open_results(path)` and the steady-state averages of the
quantities users report (`pdem average`, the sweep tables)."""
import math
import os
from collections.abc import Mapping

import h5py
import numpy as np

from .errors import SceneError
from .stats import Average, ratio_average, steady_average

# The averaged quantities: name -> (series, y component or None, weighted by the region-B
# count (5.46), divided by q_ref as `<name>_star`)
QUANTITIES = {
    "pressure": ("pressure", None, False, False),
    "shear_stress": ("stress", "shear", False, False),
    "coordination": ("coordination", None, False, False),
    "mean_temperature": ("mean_temperature", None, False, False),
    "q_cond_y": ("q_cond", 1, True, True),
    "q_conv_y": ("q_conv", 1, True, True),
    "q_rad_y": ("q_rad", 1, True, True),
    "q_tot_y": ("q_tot", 1, True, True),
    "q_trans": ("q_trans", None, False, False),
}
RATIOS = {"friction_coefficient": ("shear_stress", "pressure")}    # |<tau>| / <p>
REPORTED = ("pressure", "shear_stress", "friction_coefficient", "coordination", "mean_temperature",
            "q_cond_y", "q_conv_y", "q_trans", "q_rad_y", "q_tot_y",
            "q_cond_y_star", "q_conv_y_star", "q_rad_y_star", "q_tot_y_star")


def quantity_series(series, name):
    """(values, weights) of a reported quantity from the raw series, or None where the
    run does not model it (the heat fluxes without a thermal model). Without radiation
    q_rad is zero and q_tot = q_conv + q_cond."""
    source, component, weighted, _ = QUANTITIES[name]
    if source == "q_tot" and source not in series and "q_cond" in series:
        raw = series["q_conv"] + series["q_cond"]
    elif source == "q_rad" and source not in series and "q_cond" in series:
        raw = np.zeros_like(series["q_cond"])          # heat without radiation: no radiative flux
    elif source not in series:
        return None
    else:
        raw = series[source]
    if component == "shear":
        # the stress that resists the shear (x flow, y gradient; compressive positive)
        values = -0.5 * (raw[:, 0, 1] + raw[:, 1, 0])
    elif component is not None:
        values = raw[:, component]
    else:
        values = raw
    weights = series["n_region_b"] if weighted else None
    return np.asarray(values, dtype=np.float64), weights


def steady_averages(series, names=None, start_index=None):
    """{name: Average} for the reported quantities the series hold (or `names`).
    Each quantity's steady state starts where MSER finds it, unless start_index is given."""
    steps = np.asarray(series["step"])
    wanted = names or REPORTED
    out = {}
    for name in wanted:
        if name in QUANTITIES:
            got = quantity_series(series, name)
            if got is not None:
                out[name] = steady_average(name, got[0], steps, got[1], start_index)
        elif name.endswith("_star") and name[:-5] in QUANTITIES:
            base = out.get(name[:-5]) or steady_averages(series, [name[:-5]], start_index).get(name[:-5])
            q_ref = float(series["q_ref"][-1]) if "q_ref" in series else 0.0
            if base is not None and q_ref != 0.0:
                out[name] = Average(name, base.start_step, base.start_index, base.mean / q_ref + 0.0,
                                    abs(base.error / q_ref), base.n_samples, base.n_independent, base.steady)
        elif name in RATIOS:
            num, den = RATIOS[name]
            missing = [q for q in (num, den) if q not in out]      # the parts already averaged are reused
            parts = {**{q: out[q] for q in (num, den) if q in out},
                     **(steady_averages(series, missing, start_index) if missing else {})}
            if len(parts) == 2:
                start = max(parts[num].start_index, parts[den].start_index)
                a, _ = quantity_series(series, num)
                b, _ = quantity_series(series, den)
                avg = ratio_average(name, np.abs(a), b, steps, start)
                avg.steady = parts[num].steady and parts[den].steady
                out[name] = avg
        elif name in series:
            values = np.asarray(series[name], dtype=np.float64)
            if values.ndim == 1:
                out[name] = steady_average(name, values, steps, None, start_index)
            else:
                raise SceneError("quantity", name, "is not a scalar series; averaged quantities are: "
                                 + ", ".join(REPORTED))
        else:
            raise SceneError("quantity", name, "is not in the results; averaged quantities are: "
                             + ", ".join(REPORTED) + " or any scalar series")
    return out


class _Snapshots(Mapping):
    """step -> {field: array}, read on access."""

    def __init__(self, path, steps):
        self._path, self._steps = path, steps

    def __getitem__(self, step):
        if int(step) not in self._steps:
            raise KeyError(step)
        with h5py.File(self._path, "r") as f:
            group = f["snapshots"][str(int(step))]
            out = {name: group[name][()] for name in group}
            out["time"] = float(group.attrs["time"])
        return out

    def __iter__(self):
        return iter(self._steps)

    def __len__(self):
        return len(self._steps)


class Results:
    """A results file: `.scene` (the scene it ran), `.series` (name -> array),
    `.snapshots` (step -> fields), `.average(name)`, `.averages()`."""

    def __init__(self, path):
        self.path = os.path.abspath(path)
        try:
            with h5py.File(self.path, "r") as f:
                self.scene_text = str(f.attrs["scene"])
                self.attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
                self.series = {name: f["series"][name][()] for name in f["series"]}
                steps = sorted(int(s) for s in f.get("snapshots", {}))
                self.timings = dict(f["run"].attrs) if "run" in f else {}
        except FileNotFoundError:
            raise SceneError("RESULTS", path, "file not found") from None
        except (OSError, KeyError) as err:
            raise SceneError("RESULTS", path, f"is not a pdem results file ({err})") from None
        self.snapshots = _Snapshots(self.path, steps)
        self._scene = None

    @property
    def scene(self):
        """The scene of the run (its TOML text after overrides), loaded and derived."""
        if self._scene is None:
            from .scene import load_scene
            self._scene = load_scene(text=self.scene_text, source_dir=os.path.dirname(self.path))
        return self._scene

    def average(self, name, start_step=None):
        """Steady-state Average of one quantity (see REPORTED; or any scalar series).
        start_step: average from there instead of the MSER start."""
        return self.averages([name], start_step)[name]

    def averages(self, names=None, start_step=None):
        start = None
        if start_step is not None:
            start = int(np.searchsorted(self.series["step"], start_step))
        return steady_averages(self.series, names, start)


def open_results(path):
    return Results(path)


def nan_average(name):
    return Average(name, -1, -1, math.nan, math.nan, 0, 0.0, False)
