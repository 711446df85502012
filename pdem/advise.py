"""Which models a scene needs, from measurements (`pdem advise`, `model = "auto"`).

The thresholds are read from pdem/advice_table.json, which jobs/bench/tradeoff.py writes:
the cooling sphere against its series (the lumped and shell errors over Bi), the sheared
bed's knob errors and model costs, the view factors against ray tracing, and the
radiative conductivity against the cutoff (jobs/bench/radiative_conductivity.py). The
radiative share comes from the bed's radiative conductivity, k_rad = 4 sigma T^3 d C(phi),
against the convective flux measured in the studies (q_conv*,y = 0.11 Pe, fig3_10).
"""
import json
import math
from importlib import resources

import numpy as np

SIGMA = 5.670374419e-8
MAX_VIEW_FACTOR_INTERVAL = 10  # longer intervals look fine over the bed's strain of 2, which cannot speak for more
Q_CONV_PER_PE = 0.11          # jobs/studies/fig3_10: q_conv*,y = 0.11 Pe (phi 0.54 and 0.62, gdot* 1e-3, 1e-2)


def load_table():
    return json.loads(resources.files("pdem").joinpath("advice_table.json").read_text())


def _interp_log(x, xs, ys):
    """ys at x, linear in log x between the tabulated points, clamped at the ends."""
    lx = np.log(np.asarray(xs, float))
    return float(np.interp(math.log(x), lx, np.asarray(ys, float)))


def _sphere_error(table, knob, value, biot):
    """The cooling sphere's largest surface-temperature error for a model at this Bi."""
    rows = sorted((r for r in table["cooling_sphere"] if r["knob"] == knob and r["value"] == value
                   and r["quantity"] == "cooling_sphere_T_surface"), key=lambda r: r["biot"])
    if not rows:
        return math.inf
    return _interp_log(max(biot, 1e-12), [r["biot"] for r in rows], [r["error"] for r in rows])


def _bed_errors(table, knob, value):
    rows = [r for r in table["bed"] if r["knob"] == knob and str(r["value"]) == str(value)]
    return {r["quantity"]: r["error"] for r in rows}


def _lumped_bed_errors(table, biot):
    """The lumped model's flux errors in the sheared bed at this Bi (interpolated in log Bi)."""
    rows = [r for r in table["bed"] if r["knob"] == "thermal.model=lumped"]
    out = {}
    for q in {r["quantity"] for r in rows}:
        sub = sorted((r for r in rows if r["quantity"] == q), key=lambda r: float(r["value"]))
        out[q] = _interp_log(max(biot, 1e-12), [float(r["value"]) for r in sub], [r["error"] for r in sub])
    return out


def _cost(table, name):
    return next((r["relative_cost"] for r in table.get("models", []) if r["value"] == name), math.nan)


def _conductivity_fraction(table, phi, cutoff):
    """C(phi, cutoff) / C(phi, largest cutoff) from the radiative-conductivity beds,
    interpolated in phi between the measured volume fractions (clamped)."""
    rows = table["radiative_conductivity"]
    phis = sorted({r["phi"] for r in rows})
    fractions = []
    for p in phis:
        sub = sorted((r for r in rows if r["phi"] == p), key=lambda r: r["cutoff_in_diameters"])
        best = sub[-1]["conductivity_over_4_sigma_T3_d"]
        fractions.append(np.interp(cutoff, [r["cutoff_in_diameters"] for r in sub],
                                   [r["conductivity_over_4_sigma_T3_d"] / best for r in sub]))
    return float(np.interp(phi, phis, fractions))


def _converged_conductivity(table, phi):
    rows = table["radiative_conductivity"]
    phis = sorted({r["phi"] for r in rows})
    best = [max((r for r in rows if r["phi"] == p), key=lambda r: r["cutoff_in_diameters"])
            ["conductivity_over_4_sigma_T3_d"] for p in phis]
    return float(np.interp(phi, phis, best))


def advise(scene, tolerance=0.01, table=None):
    """{"thermal": {...}, "radiation": {...}, "warnings": [...], "tolerance": ...}."""
    table = table or load_table()
    d = scene.derived
    warnings = []
    thermal = _advise_thermal(scene, tolerance, table, warnings)
    radiation = _advise_radiation(scene, tolerance, table, thermal, warnings)
    if (d.max_diameter / d.min_diameter > 2.0 and radiation["model"] != "none"
            and scene.radiation.solid_angle == "fit"):
        warnings.append(f"size ratio {d.max_diameter / d.min_diameter:.3g}: the view-factor fit (5.21-5.24) was "
                        "calibrated for equal spheres; unequal pairs may err by several %: use "
                        "radiation.solid_angle = 'exact'")
    return {"tolerance": tolerance, "thermal": thermal, "radiation": radiation, "warnings": warnings}


KEYS = ("model", "shells", "coupling_interval", "cutoff", "surface_points", "view_factor_interval",
        "update_interval", "expected_error", "relative_cost", "reason")


def _advise_thermal(scene, tol, table, warnings):
    out = dict.fromkeys(KEYS)
    th = scene.derived.thermal
    if th is None:       # thermal keys beside thermal.model = "none" are refused: this scene has none
        out.update(model="none", expected_error={}, relative_cost=1.0,
                   reason="the scene has no thermal keys: it asks for no heat, so it stays without thermal")
        return out
    bi = th.biot
    lumped = _sphere_error(table, "thermal.model=lumped", 1, bi)
    lumped_bed = _lumped_bed_errors(table, bi)
    if lumped <= tol and all(e <= tol for q, e in lumped_bed.items() if q in ("q_cond_y", "q_trans", "mean_temperature")):
        model, shells = "lumped", 1
        error = lumped
        reason = (f"Bi = {bi:.3g}: a uniform particle temperature errs by {lumped:.2g} of the temperature "
                  f"difference at the surface (cooling sphere), within the tolerance {tol:g}")
    else:
        options = sorted({r["value"] for r in table["cooling_sphere"] if r["knob"] == "thermal.shells"})
        shells = next((n for n in options if _sphere_error(table, "thermal.shells", n, bi) <= tol), options[-1])
        error = _sphere_error(table, "thermal.shells", shells, bi)
        model = "radial"
        reason = (f"Bi = {bi:.3g}: the lumped model errs by {lumped:.2g} at the surface; {shells} shells keep "
                  f"the surface temperature within {error:.2g} (cooling sphere)")
        if error > tol:
            warnings.append(f"no tabulated shell count reaches the tolerance {tol:g} at Bi = {bi:.3g}; "
                            f"{shells} shells err by {error:.2g}")
    bed = _bed_errors(table, "thermal.shells", shells) if model == "radial" else lumped_bed
    interval = th.interval
    interval_error = _bed_errors(table, "thermal.coupling_interval", "default")
    expected = {"temperature": error}
    for q in ("q_cond_y", "q_conv_y", "q_trans", "mean_temperature"):
        values = [v for v in (bed.get(q), interval_error.get(q)) if v is not None]
        if values:
            expected[q] = float(sum(values))
    out.update(model=model, shells=shells, coupling_interval=interval, expected_error=expected,
               relative_cost=_cost(table, "lumped" if model == "lumped" else "radial"), reason=reason)
    given = scene.raw.get("thermal", {})
    if given.get("model") in ("lumped", "radial") and given["model"] != model:
        warnings.append(f"thermal.model = {given['model']!r} is fixed in the scene; the advice is {model!r}")
    if model == "radial" and "shells" in given and given["shells"] < shells:
        warnings.append(f"thermal.shells = {given['shells']} is fixed in the scene; {shells} are needed for "
                        f"the tolerance {tol:g}")
    return out


def _temperature_scale(th):
    temps = [t for t in (th.top, th.bottom, th.initial, th.fluid) if t is not None]
    return min(temps), max(temps)


def _advise_radiation(scene, tol, table, thermal, warnings):
    out = dict.fromkeys(KEYS)
    none = dict(model="none", expected_error={}, relative_cost=1.0)
    d = scene.derived
    th = d.thermal
    if thermal["model"] == "none" or th is None:
        return out | none | {"reason": "no thermal model: radiation needs particle temperatures"}
    t_low, t_high = _temperature_scale(th)
    file_temperatures = scene.initial_state is not None and scene.initial_state.has_temperature
    if th.top is None and not file_temperatures:
        return out | none | {"reason": "no temperature difference is imposed across the bed (no top and bottom "
                                        "temperatures, one start temperature): the particles stay alike, so "
                                        "radiation between them carries next to nothing"}
    if t_high - t_low <= 0.0:
        return out | none | {"reason": "every temperature of the scene is equal: no net radiation"}
    r = scene.raw.get("radiation", {})
    eps = float(r.get("emissivity", 1.0))
    phi = d.volume_fraction
    t_mean = 0.5 * (t_high + t_low)
    grey = eps / (2.0 - eps)               # grey exchange of two facing surfaces
    k_rad = 4 * SIGMA * t_mean ** 3 * d.mean_diameter * _converged_conductivity(table, phi) * grey
    q_rad = k_rad / th.conductivity                     # q_rad*,y = k_rad / lambda_p
    q_conv = Q_CONV_PER_PE * th.peclet
    share = q_rad / (q_rad + q_conv)     # conduction left out: an upper bound of the share
    if share <= tol:
        return out | none | {"expected_error": {"q_tot_y": share},
                             "reason": f"radiation would carry at most {share:.2g} of the heat flux "
                                       f"(k_rad / lambda_p = {q_rad:.2g} at {t_mean:.4g} K, phi {phi:.3g}, "
                                       f"eps {eps:g}, against q_conv* = {q_conv:.2g}), below the tolerance {tol:g}"}
    needed = min(1.0, tol / share)           # relative accuracy q_rad needs so that q_tot is within tol
    cutoffs = sorted({row["cutoff_in_diameters"] for row in table["radiative_conductivity"]})
    cutoff = next((c for c in cutoffs if 1.0 - _conductivity_fraction(table, phi, c) <= needed), cutoffs[-1])
    cutoff_error = 1.0 - _conductivity_fraction(table, phi, cutoff)
    # surface points: the q_rad they give in the sheared bed against 1,600 (the bed row of
    # view factors errs more, but q_rad sums over many pairs)
    by_points = sorted(((int(row["value"]), row["error"]) for row in table["bed"]
                        if row["knob"] == "radiation.surface_points" and row["quantity"] == "q_rad_y"))
    points, points_error = next(((n, e) for n, e in by_points if e <= needed), by_points[-1] if by_points
                                else (400, math.nan))
    two = [row["error"] for row in table["view_factors"] if row["quantity"] == "view_factor_two_spheres"]
    floor = min(two) if two else 0.0
    intervals = sorted({row["value"] for row in table["bed"] if row["knob"] == "radiation.view_factor_interval"},
                       key=float)
    # the bed runs cover a strain of 2: intervals beyond what they can test (view factors
    # refreshed at least 10 times per run) are not advised
    vfi = 1
    intervals = [v for v in intervals if float(v) <= MAX_VIEW_FACTOR_INTERVAL]
    for value in intervals:
        if _bed_errors(table, "radiation.view_factor_interval", value).get("q_rad_y", math.inf) <= needed:
            vfi = max(vfi, int(value))
    updates = sorted({row["value"] for row in table["bed"] if row["knob"] == "radiation.update_interval"}, key=float)
    update = 1
    for value in updates:
        if _bed_errors(table, "radiation.update_interval", value).get("q_rad_y", math.inf) <= needed:
            update = max(update, int(value))
    q_rad_error = cutoff_error + (points_error if math.isfinite(points_error) else 0.0)
    out.update(model="view_factor", cutoff=cutoff, surface_points=points, view_factor_interval=vfi,
               update_interval=update, expected_error={"q_rad_y": q_rad_error, "q_tot_y": q_rad_error * share},
               relative_cost=_cost(table, "radial+radiation"),
               reason=(f"radiation may carry {share:.2g} of the heat flux (k_rad / lambda_p = {q_rad:.2g} at "
                       f"{t_mean:.4g} K, phi {phi:.3g}); a {cutoff:g} d cutoff keeps {1 - cutoff_error:.3g} of "
                       f"the converged radiative conductivity"))
    if floor > needed:
        warnings.append(f"the view factors of two spheres err by {floor:.2g} against ray tracing at any "
                        f"radiation.surface_points (the dissertation's solid-angle fit): above the {needed:.2g} "
                        "q_rad needs here")
    given = scene.raw.get("radiation", {})
    if "cutoff" in given and given["cutoff"] < cutoff:
        frac = _conductivity_fraction(table, phi, float(given["cutoff"]))
        warnings.append(f"radiation.cutoff = {given['cutoff']} d at phi {phi:.3g} gives {frac:.2f} of the converged "
                        f"radiative conductivity; use {cutoff:g} or more")
    if given.get("model") == "none":
        warnings.append(f"radiation.model = 'none' is fixed in the scene, but radiation may carry {share:.2g} "
                        "of the heat flux")
    return out


def one_line(advice):
    th, rad = advice["thermal"], advice["radiation"]
    t = th["model"] + (f" ({th['shells']} shells, coupling interval {th['coupling_interval']})"
                       if th["model"] == "radial" else
                       (f" (coupling interval {th['coupling_interval']})" if th["model"] == "lumped" else ""))
    r = rad["model"] + (f" (cutoff {rad['cutoff']:g} d, {rad['surface_points']} points, view factors every "
                        f"{rad['view_factor_interval']} updates)" if rad["model"] == "view_factor" else "")
    warn = f"; {len(advice['warnings'])} warning(s)" if advice["warnings"] else ""
    return f"advice (tolerance {advice['tolerance']:g}): thermal {t}, radiation {r}{warn}"
