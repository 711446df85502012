"""Run one of the dissertation's studies and draw its figure.

    python jobs/studies/study.py fig3_9              # sweep_small.toml, --jobs 2, figure, fits
    python jobs/studies/study.py fig3_9 --full --slurm   # the cluster-sized sweep as an array job
    python jobs/studies/study.py fig3_9 --figure-only    # redraw from the existing table

The sweep runs with `pdem sweep` (resumable: run it again after an interruption); the
table lands in <study>/small/ (or full/), the figure in <study>/<study>[_full].png and the
fitted numbers, with their 95 % intervals, in <study>/fits[_full].json (also printed).
"""
import argparse
import json
import math
import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))


def _table(out):
    from pdem.sweep import read_table
    return read_table(os.path.join(out, "table.csv"))


def _fit(table, x, y, mask=None, err=True):
    from pdem.plot import power_fit
    keep = np.ones(len(table[x]), bool) if mask is None else mask
    e = table.get(y.replace("_mean", "_err")) if err else None
    return power_fit(np.asarray(table[x])[keep], np.asarray(table[y])[keep],
                     None if e is None else np.asarray(e)[keep])


def fig3_9(out, png):
    from pdem.plot import plot_table
    fits = plot_table(os.path.join(out, "table.csv"), "gdot_star", "q_cond_y_star", png, by="biot", logx=True,
                      logy=True, fit="power", fit_range=(1e-4, 3.1e-2),
                      title="Fig. 3.9 (a): phi 0.58, Pe 0.01; fit below gdot* = 0.1 (dissertation: slope 2)")
    return {"slope_quasi_static_by_biot": fits, "dissertation": 2.0}


def fig3_10(out, png):
    from pdem.plot import plot_table
    result = {"dissertation": "slope ~1 in Pe (Rognon et al.: q_conv,y = 1e-2 q_s tau, tau ~ gdot* Pe)"}
    base, ext = os.path.splitext(png)
    for phi in (0.54, 0.62):
        fits = plot_table(os.path.join(out, "table.csv"), "peclet", "q_conv_y_star", png if phi == 0.54 else
                          f"{base}_phi{phi}{ext}", by="gdot_star", logx=True, logy=True, fit="power",
                          where=[f"particles.volume_fraction={phi}"],
                          title=f"Fig. 3.10: q_conv*,y against Pe at phi {phi}, Bi 1e-3")
        result[f"slope_phi_{phi}"] = fits
    return result


def _onset(bi, q, drop=0.9):
    """The Biot number at which q falls below `drop` of its low-Bi plateau (log interpolation)."""
    order = np.argsort(bi)
    bi, q = np.asarray(bi)[order], np.asarray(q)[order]
    plateau = q[0]
    below = np.nonzero(q < drop * plateau)[0]
    if not len(below) or below[0] == 0:
        return None
    k = below[0]
    lb = np.log10(bi[k - 1]) + (np.log10(bi[k]) - np.log10(bi[k - 1])) * (q[k - 1] - drop * plateau) / (q[k - 1] - q[k])
    return float(10 ** lb)


def fig3_12(out, png):
    from pdem.plot import plot_table
    table = _table(out)
    result = {"dissertation": {"Pe 0.01": 1e-2, "Pe 100": 1.0}, "onset_definition":
              "Bi where q_cond*,y falls below 90 % of its value at the smallest Bi"}
    base, ext = os.path.splitext(png)
    for phi in (0.58, 0.62):
        plot_table(os.path.join(out, "table.csv"), "biot", "q_cond_y_star", png if phi == 0.58 else
                   f"{base}_phi{phi}{ext}", by="peclet", logx=True, logy=True,
                   where=[f"particles.volume_fraction={phi}"],
                   title=f"Fig. 3.12: q_cond*,y against Bi at phi {phi}, gdot* 1e-2")
        for pe in (0.01, 100.0):
            mask = np.isclose(table["particles.volume_fraction"], phi) & np.isclose(table["peclet"], pe)
            result[f"onset_phi_{phi}_Pe_{pe:g}"] = _onset(table["biot"][mask], table["q_cond_y_star_mean"][mask])
    return result


def fig4_5(out, png):
    """log q* = log c - m log Bi + n log p*: m from the collapse, n the linearity; per regime."""
    from scipy import stats
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    table = _table(out)
    q, qe = table["q_cond_y_star_mean"], table["q_cond_y_star_err"]
    p, bi = table["pressure_star_mean"], table["biot"]
    coord = table["coordination_mean"]
    result = {"dissertation": {"m": 0.82, "unjammed": "Bi^m q* = 0.010 p*", "jammed": "Bi^m q* = 0.314 p*"},
              "jammed_definition": "coordination >= 4 (mean contacts per particle; isostatic frictional bound)"}
    ok = np.isfinite(q) & (q > 0) & np.isfinite(p) & (p > 0)
    jammed = coord >= 4.0

    def collapse(mask):
        n = int(mask.sum())
        if n < 4:
            return None
        design = np.stack([np.ones(n), -np.log(bi[mask]), np.log(p[mask])], axis=1)
        coef, *_ = np.linalg.lstsq(design, np.log(q[mask]), rcond=None)
        resid = np.log(q[mask]) - design @ coef
        dof = n - 3
        cov = np.linalg.inv(design.T @ design) * (resid @ resid / dof)
        t = stats.t.ppf(0.975, dof)
        return {"m": float(coef[1]), "m_interval": [float(coef[1] - t * math.sqrt(cov[1, 1])),
                                                   float(coef[1] + t * math.sqrt(cov[1, 1]))],
                "n": float(coef[2]), "n_interval": [float(coef[2] - t * math.sqrt(cov[2, 2])),
                                                   float(coef[2] + t * math.sqrt(cov[2, 2]))],
                "prefactor": float(math.exp(coef[0])), "points": n}
    result["all"] = collapse(ok)
    result["unjammed"] = collapse(ok & ~jammed)
    result["jammed"] = collapse(ok & jammed)
    m = result["all"]["m"] if result["all"] else 0.82
    fig, ax = plt.subplots(figsize=(6.5, 4.8))
    for mask, label, marker in ((ok & ~jammed, "unjammed", "o"), (ok & jammed, "jammed", "s")):
        if mask.any():
            ax.errorbar(p[mask], bi[mask] ** m * q[mask], yerr=bi[mask] ** m * qe[mask], fmt=marker,
                        capsize=3, label=f"{label} ({int(mask.sum())} points)")
    grid = np.geomspace(np.nanmin(p[ok]), np.nanmax(p[ok]), 20)
    for name, style in (("unjammed", "--"), ("jammed", ":")):
        f = result.get(name)
        if f:
            ax.plot(grid, f["prefactor"] * grid ** f["n"], style,
                    label=f"{name}: n = {f['n']:.2f} [{f['n_interval'][0]:.2f}, {f['n_interval'][1]:.2f}]")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("p d / k_n")
    ax.set_ylabel(f"Bi^m q_cond*,y  (m = {m:.2f} fitted)")
    ax.set_title("Fig. 4.5: wall-bounded shear, mu 0.5 (dissertation m = 0.82, n = 1)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    return result


def fig5_22(out, png):
    from pdem.plot import plot_table
    table = _table(out)
    table["pi1_pi2"] = table["pi1"] * table["pi2"]
    fits = plot_table(os.path.join(out, "table.csv"), "pi1_pi2", "q_rad_y_star", png, logx=True, logy=True,
                      fit="power", table=table,
                      title="Fig. 5.22: q_rad*,y against Pi1 Pi2 (dissertation: slope 2/3)")
    by_pi1 = {}
    for pi1 in sorted(set(np.round(table["pi1"], 12))):
        mask = np.isclose(table["pi1"], pi1)
        by_pi1[f"{pi1:g}"] = _fit(table, "pi2", "q_rad_y_star_mean", mask)
    return {"slope_all": fits, "slope_in_pi2_at_fixed_pi1": by_pi1, "dissertation": 2.0 / 3.0}


def rheology(out, png):
    """mu(I) = mu_s + (mu_2 - mu_s) / (1 + I_0 / I) (Jop, Forterre & Pouliquen 2006) and
    phi(I) = phi_c - a I (da Cruz et al. 2005), fitted by least squares."""
    from scipy.optimize import curve_fit
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    table = _table(out)
    inertial, mu, mu_e = table["inertial_number"], table["friction_coefficient_mean"], table["friction_coefficient_err"]
    phi = table["particles.volume_fraction"]
    ok = np.isfinite(inertial) & np.isfinite(mu) & (inertial > 0)
    law = lambda i, mu_s, mu_2, i0: mu_s + (mu_2 - mu_s) / (1 + i0 / i)
    result = {"reference": "3-D frictional spheres, mu_p = 0.5: mu_s ~ 0.35-0.38, phi_c ~ 0.58-0.59 "
                           "(Chialvo, Sun & Sundaresan, PRE 85 (2012) 021305)"}
    try:
        popt, pcov = curve_fit(law, inertial[ok], mu[ok], p0=(0.35, 0.7, 0.3), maxfev=20000)
        perr = np.sqrt(np.diag(pcov)) * 1.96
        result["mu_of_I"] = {"mu_s": [popt[0], perr[0]], "mu_2": [popt[1], perr[1]], "I_0": [popt[2], perr[2]],
                             "note": "value and 95 % half-width"}
    except (RuntimeError, ValueError) as err:
        result["mu_of_I"] = f"fit failed: {err}"
        popt = None
    dense = ok & (inertial < 0.2)
    if dense.sum() >= 3:
        coef, cov = np.polyfit(inertial[dense], phi[dense], 1, cov=True)
        result["phi_of_I"] = {"phi_c": [float(coef[1]), float(1.96 * math.sqrt(cov[1, 1]))],
                              "a": [float(-coef[0]), float(1.96 * math.sqrt(cov[0, 0]))], "fit_range": "I < 0.2"}
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for gdot in sorted(set(table["gdot_star"])):
        mask = ok & np.isclose(table["gdot_star"], gdot)
        axes[0].errorbar(inertial[mask], mu[mask], yerr=mu_e[mask], xerr=table["inertial_number_err"][mask],
                         fmt="o", capsize=3, label=f"gdot* = {gdot:g}")
        axes[1].errorbar(inertial[mask], phi[mask], xerr=table["inertial_number_err"][mask], fmt="o", capsize=3,
                         label=f"gdot* = {gdot:g}")
    grid = np.geomspace(np.nanmin(inertial[ok]), np.nanmax(inertial[ok]), 50)
    if popt is not None:
        axes[0].plot(grid, law(grid, *popt), "--", label=f"mu_s {popt[0]:.3f}, mu_2 {popt[1]:.3f}, I_0 {popt[2]:.3f}")
    if "phi_of_I" in result:
        pc, a = result["phi_of_I"]["phi_c"][0], result["phi_of_I"]["a"][0]
        axes[1].plot(grid[grid < 0.2], pc - a * grid[grid < 0.2], "--", label=f"phi_c {pc:.3f} - {a:.3f} I")
    for ax, name in zip(axes, ("mu = |tau| / p", "phi")):
        ax.set_xscale("log")
        ax.set_xlabel("I = gamma d / sqrt(p / rho_p)")
        ax.set_ylabel(name)
        ax.legend(fontsize=7)
    fig.suptitle("rheology of the sheared box, mu_p = 0.5, e = 0.9", fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    return result


STUDIES = {"fig3_9": fig3_9, "fig3_10": fig3_10, "fig3_12": fig3_12, "fig4_5": fig4_5, "fig5_22": fig5_22,
           "rheology": rheology}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("study", choices=sorted(STUDIES))
    parser.add_argument("--full", action="store_true", help="sweep.toml (cluster sized) instead of sweep_small.toml")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--slurm", action="store_true", help="write the array job of the sweep and stop")
    parser.add_argument("--figure-only", action="store_true", help="redraw from the existing table")
    args = parser.parse_args(argv)
    folder = os.path.join(HERE, args.study)
    kind = "full" if args.full else "small"
    sweep = os.path.join(folder, "sweep.toml" if args.full else "sweep_small.toml")
    out = os.path.join(folder, kind)
    if not args.figure_only:
        cmd = [sys.executable, "-m", "pdem", "sweep", sweep, "--out", out, "--jobs", str(args.jobs)]
        if args.slurm:
            cmd.append("--slurm")
        code = subprocess.call(cmd)
        if code or args.slurm:
            return code
    suffix = "_full" if args.full else ""
    png = os.path.join(folder, f"{args.study}{suffix}.png")
    result = STUDIES[args.study](out, png)
    with open(os.path.join(folder, f"fits{suffix}.json"), "w") as fh:
        json.dump(result, fh, indent=2, default=float)
    print(json.dumps(result, indent=2, default=float))
    print(f"wrote {png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
