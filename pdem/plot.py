"""Figures (matplotlib, the optional extra `plot`): a results file's series with the
steady window, profiles across y and a temperature slice; any table column against
another with error bars and power-law fits."""
import math
import os

import numpy as np

from .errors import SceneError


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise SceneError("pdem plot", "matplotlib", "is not installed: python -m pip install -e \".[plot]\"") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


SERIES_PANELS = ("pressure", "shear_stress", "friction_coefficient", "coordination", "mean_temperature",
                 "q_cond_y_star", "q_conv_y_star", "q_rad_y_star")


def _steady_series(res, name):
    """(values per sample, Average) of a reported quantity, or None."""
    from .results import quantity_series
    series = res.series
    if name == "friction_coefficient":
        tau, _ = quantity_series(series, "shear_stress")
        p, _ = quantity_series(series, "pressure")
        values = np.divide(np.abs(tau), p, out=np.full(len(p), np.nan), where=p > 0)
    elif name.endswith("_star"):
        got = quantity_series(series, name[:-5]) if "q_ref" in series else None
        if got is None or float(series["q_ref"][-1]) == 0.0:
            return None
        values = got[0] / float(series["q_ref"][-1])
    else:
        got = quantity_series(series, name)
        if got is None:
            return None
        values = got[0]
    return values, res.average(name)


def plot_results(path, out_dir):
    """series.png, profiles.png and temperature_slice.png (with a thermal model) in out_dir."""
    from .results import open_results
    plt = _pyplot()
    res = open_results(path)
    os.makedirs(out_dir, exist_ok=True)
    written = []
    series = res.series
    x_name = "strain" if np.any(series["strain"] > 0) else "time"
    x = series[x_name]
    panels = [(name, got) for name in SERIES_PANELS if (got := _steady_series(res, name)) is not None]
    cols = 2
    rows = math.ceil(len(panels) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(11, 2.6 * rows), squeeze=False, sharex=True)
    for ax, (name, (values, avg)) in zip(axes.flat, panels):
        ax.plot(x, values, lw=0.8, color="0.3")
        if 0 <= avg.start_index < len(x):
            ax.axvspan(x[avg.start_index], x[-1], color="tab:green", alpha=0.12,
                       label="steady window (MSER-5)" if avg.steady else "window (not steady)")
            ax.axhline(avg.mean, color="tab:green", lw=1.2,
                       label=f"mean {avg.mean:.4g} ± {avg.error:.2g}")
            if math.isfinite(avg.error):
                ax.axhspan(avg.mean - avg.error, avg.mean + avg.error, color="tab:green", alpha=0.25)
        ax.set_ylabel(name)
        ax.legend(fontsize=7, loc="best")
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax in axes[-1]:
        ax.set_xlabel(x_name)
    fig.suptitle(os.path.basename(path))
    fig.tight_layout()
    written.append(_save(fig, os.path.join(out_dir, "series.png"), plt))

    # profiles across y: mean x velocity (series, steady window) and temperature (snapshots in it)
    scene = res.scene
    height = scene.derived.box[1]
    start = res.average("pressure").start_index
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), squeeze=False)
    profile = series["velocity_profile"][max(start, 0):]
    bins = profile.shape[1]
    y_mid = (np.arange(bins) + 0.5) / bins
    axes[0, 0].plot(profile.mean(axis=0), y_mid, "o-", label="steady-window mean")
    axes[0, 0].set_xlabel("mean v_x [m/s]")
    axes[0, 0].set_ylabel("y / H")
    axes[0, 0].legend(fontsize=8)
    steps = sorted(res.snapshots)
    start_step = int(series["step"][max(start, 0)])
    chosen = [s for s in steps if s >= start_step] or steps[-1:]
    temperature = None
    if chosen and "T_vol" in res.snapshots[chosen[-1]]:
        sums, counts = np.zeros(bins), np.zeros(bins)
        for step in chosen:
            snap = res.snapshots[step]
            index = np.clip((snap["x"][:, 1] / height * bins).astype(int), 0, bins - 1)
            sums += np.bincount(index, weights=snap["T_vol"], minlength=bins)
            counts += np.bincount(index, minlength=bins)
        temperature = sums / np.maximum(counts, 1)
        axes[0, 1].plot(temperature, y_mid, "o-", color="tab:red", label=f"{len(chosen)} snapshot(s)")
        axes[0, 1].set_xlabel("mean T_vol [K]")
        axes[0, 1].legend(fontsize=8)
    else:
        axes[0, 1].text(0.5, 0.5, "no thermal model", ha="center", transform=axes[0, 1].transAxes)
    axes[0, 1].set_ylabel("y / H")
    fig.tight_layout()
    written.append(_save(fig, os.path.join(out_dir, "profiles.png"), plt))

    if steps and "T_vol" in res.snapshots[steps[-1]]:
        from matplotlib.collections import EllipseCollection
        snap = res.snapshots[steps[-1]]
        lz = scene.derived.box[2]
        z = snap["x"][:, 2]
        r = snap["radius"]
        cut = np.abs(z - 0.5 * lz) < r          # the spheres the mid-plane z = Lz/2 cuts
        half_chord = np.sqrt(np.maximum(r[cut] ** 2 - (z[cut] - 0.5 * lz) ** 2, 0.0))
        fig, ax = plt.subplots(figsize=(6.5, 6))
        coll = EllipseCollection(2 * half_chord, 2 * half_chord, np.zeros(cut.sum()), units="xy",
                                 offsets=snap["x"][cut, :2], offset_transform=ax.transData, cmap="inferno")
        coll.set_array(snap["T_vol"][cut])
        ax.add_collection(coll)
        ax.set_xlim(0, scene.derived.box[0])
        ax.set_ylim(0, height)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"T_vol in the plane z = Lz/2, step {steps[-1]}")
        fig.colorbar(coll, ax=ax, label="T_vol [K]")
        fig.tight_layout()
        written.append(_save(fig, os.path.join(out_dir, "temperature_slice.png"), plt))
    return written


def _save(fig, path, plt):
    tmp = path + ".partial.png"
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)
    return path


def power_fit(x, y, err=None):
    """y = a x^b by least squares in log-log (weighted by the relative errors where given,
    the covariance scaled by the scatter): {prefactor, exponent, low, high, n}, the
    95 % interval of b from Student's t with n - 2 degrees of freedom."""
    from scipy import stats
    x, y = np.asarray(x, float), np.asarray(y, float)
    keep = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if err is not None:
        err = np.asarray(err, float)
        keep &= np.isfinite(err) | np.isnan(err)
    n = int(keep.sum())
    if n < 3:
        return None
    lx, ly = np.log(x[keep]), np.log(y[keep])
    if err is not None and np.all(np.isfinite(err[keep])) and np.all(err[keep] > 0):
        w = 1.0 / (err[keep] / y[keep]) ** 2
    else:
        w = np.ones(n)
    design = np.stack([np.ones(n), lx], axis=1)
    wd = design * w[:, None]
    normal = design.T @ wd
    coef = np.linalg.solve(normal, wd.T @ ly)
    resid = ly - design @ coef
    dof = n - 2
    scale = float(np.sum(w * resid ** 2) / dof) if dof > 0 else math.nan
    cov = np.linalg.inv(normal) * scale
    half = stats.t.ppf(0.975, dof) * math.sqrt(cov[1, 1]) if dof > 0 else math.nan
    b = float(coef[1])
    return {"prefactor": float(math.exp(coef[0])), "exponent": b, "low": b - half, "high": b + half, "n": n}


def _column(table, name, path):
    if name in table:
        return name
    if name + "_mean" in table:
        return name + "_mean"
    raise SceneError(f"{os.path.basename(path)}: column", name, "not in the table; columns are: "
                     + ", ".join(c for c in table if not c.endswith(("_err", "_start", "_n_independent"))))


def _error_column(table, column):
    base = column[:-5] if column.endswith("_mean") else column
    return table.get(base + "_err")


def _select(table, where, path):
    """Rows where every COLUMN=VALUE of `where` holds (numbers compared to 1e-9 relative)."""
    mask = None
    for item in where or ():
        if "=" not in item:
            raise SceneError("--where", item, "give COLUMN=VALUE")
        name, value = item.split("=", 1)
        column = table[_column(table, name.strip(), path)]
        try:
            keep = np.isclose(np.asarray(column, float), float(value), rtol=1e-9, atol=0.0)
        except ValueError:
            keep = column == value.strip()
        mask = keep if mask is None else mask & keep
    if mask is None:
        return table
    if not mask.any():
        raise SceneError("--where", " ".join(where), "selects no row of the table")
    return {k: np.asarray(v)[mask] for k, v in table.items()}


def plot_table(path, x, y, out, by=None, logx=False, logy=False, fit=None, where=None, fit_range=None,
               table=None, title=None):
    """y against x with error bars, one curve per value of `by`; returns {label: fit}.
    where: ["COLUMN=VALUE", ...] selects rows; fit_range: (lo, hi) of x for the fit."""
    from .sweep import read_table
    plt = _pyplot()
    table = _select(table if table is not None else read_table(path), where, path)
    xc, yc = _column(table, x, path), _column(table, y, path)
    xv, yv = np.asarray(table[xc], float), np.asarray(table[yc], float)
    xe, ye = _error_column(table, xc), _error_column(table, yc)
    groups = [(None, np.ones(len(xv), bool))]
    if by:
        bc = _column(table, by, path)
        values = table[bc]
        groups = [(v, values == v) for v in dict.fromkeys(values.tolist())]
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    fits = {}
    for value, mask in groups:
        order = np.argsort(xv[mask])
        label = f"{by} = {value:.4g}" if isinstance(value, float) else (f"{by} = {value}" if by else yc)
        xs, ys = xv[mask][order], yv[mask][order]
        yerr = None if ye is None else np.asarray(ye, float)[mask][order]
        xerr = None if xe is None else np.asarray(xe, float)[mask][order]
        result = None
        if fit == "power":
            in_range = np.ones(len(xs), bool) if fit_range is None else (xs >= fit_range[0]) & (xs <= fit_range[1])
            result = power_fit(xs[in_range], ys[in_range], None if yerr is None else yerr[in_range])
            if result is not None:
                fits[label] = result
                label += (f": exponent {result['exponent']:.3g} "
                          f"[{result['low']:.3g}, {result['high']:.3g}] (95 %)")
        drawn = ax.errorbar(xs, ys, yerr=yerr, xerr=xerr, fmt="o", capsize=3, label=label)
        if result is not None:
            fitted = xs[in_range & (xs > 0)]
            grid = np.geomspace(np.nanmin(fitted), np.nanmax(fitted), 50)
            ax.plot(grid, result["prefactor"] * grid ** result["exponent"], "--", lw=1, color=drawn[0].get_color())
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xc)
    ax.set_ylabel(yc)
    ax.legend(fontsize=7)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise SceneError("-o", out, f"folder {folder} does not exist")
    _save(fig, out, plt)
    return fits
