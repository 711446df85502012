"""Heat inside particles, to the fluid and through contacts, against analytic
solutions, the energy budget and the maximum principle."""
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
from scipy.optimize import brentq

from conftest import SCENES, simulation

R, ALPHA, LAM, RHO, CP = 5e-3, 100.0, 1.0, 1000.0, 300.0     # Table 3.6
DIFFUSIVITY = LAM / (RHO * CP)


def sphere_roots(bi, count=80):
    """Roots of 1 - z cot z = Bi (Bi = alpha R / lambda), one in each ((n-1) pi, n pi)."""
    f = lambda z: 1.0 - z / np.tan(z) - bi
    return np.array([brentq(f, (n - 1) * np.pi + 1e-13, n * np.pi - 1e-13, xtol=1e-15, rtol=1e-15)
                     for n in range(1, count + 1)])


def cooling_sphere(rstar, fo, bi):
    """(T - T_f)/(T0 - T_f) in a sphere cooled at its surface (Crank 6.39-6.41), the
    series summed until its terms fall below 1e-12 (converged to 1e-10)."""
    z = sphere_roots(bi)
    c = 4.0 * (np.sin(z) - z * np.cos(z)) / (2.0 * z - np.sin(2.0 * z))
    terms = c * np.exp(-z ** 2 * fo) * np.sinc(np.outer(np.atleast_1d(rstar), z) / np.pi)
    assert np.abs(terms[:, -1]).max() < 1e-12
    return terms.sum(axis=1)


def test_the_series_evaluator_is_right():
    # Fo -> 0: the initial temperature inside; at the centre for large Fo: one-term
    assert np.allclose(cooling_sphere([0.0, 0.5], 0.002, 0.5), 1.0, atol=1e-9)
    z1 = sphere_roots(0.5)[0]
    c1 = 4 * (np.sin(z1) - z1 * np.cos(z1)) / (2 * z1 - np.sin(2 * z1))
    assert abs(cooling_sphere([0.0], 2.0, 0.5)[0] - c1 * np.exp(-z1 ** 2 * 2.0)) < 1e-12


def run_cooling(tmp_path, *sets):
    out = tmp_path / ("cs" + "_".join(s.replace("=", "").replace(".", "") for s in sets) + ".h5")
    args = [sys.executable, "-m", "pdem.cli", "run", os.path.join(SCENES, "cooling_sphere.toml"), "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    result = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    return h5py.File(out)


def errors(f, times, dt_steps):
    radii = f["thermal/shell_radii"][()]
    out = []
    for t in times:
        T = f[f"snapshots/{int(round(t / dt_steps))}/T"][0]
        out.append(np.max(np.abs((T - 300.0) / 500.0 - cooling_sphere(radii, DIFFUSIVITY * t / R ** 2, ALPHA * R / LAM))))
    return np.array(out)


def test_cooling_sphere_matches_the_analytic_solution(tmp_path):
    f = run_cooling(tmp_path)
    assert f["snapshots/0/T"].shape == (1, 16)
    assert np.all(errors(f, (2, 5, 8, 10), 1e-3) < 1e-3)
    # the budget: stored energy fell by exactly what went to the fluid
    e, q = f["series/thermal_energy"][()], f["series/thermal_energy_transferred"][()]
    assert np.allclose(e[0] - e, q, rtol=0, atol=1e-10 * e[0])


def test_cooling_sphere_error_falls_at_second_order(tmp_path):
    small_dt = ("integration.time_step=2.5e-4", "integration.steps=40000", "output.snapshot_interval=4000")
    err = [errors(run_cooling(tmp_path, f"thermal.shells={n}", *small_dt), (5, 10), 2.5e-4).max() for n in (6, 12, 24)]
    assert 3.0 < err[0] / err[1] < 5.0
    assert 2.5 < err[1] / err[2] < 5.0


def _one_sphere(model, bi_r, shells=16, dt=1e-3):
    tables = {"particles": {"count": 1, "diameter": 2 * R, "density": RHO, "arrangement": "lattice"},
              "box": {"boundary": "periodic", "size": [0.05, 0.05, 0.05]},
              "contact": {"stiffness": 1.0}, "integration": {"time_step": dt},
              "thermal": {"model": model, "conductivity": LAM, "heat_capacity": CP,
                          "heat_transfer_coefficient": bi_r * LAM / R, "fluid_temperature": 300.0,
                          "initial_temperature": 800.0, "coupling_interval": 1,
                          **({"shells": shells} if model == "radial" else {})}}
    return simulation(tables, x=[[0.025] * 3], v=[[0.0] * 3], radius=[R])


def test_lumped_cools_as_exp_minus_three_bi_fo():
    bi_r = 1e-4
    sim = _one_sphere("lumped", bi_r)
    sim.run(5000)
    fo = DIFFUSIVITY * sim.time / R ** 2
    theta = (sim.thermal.T[0, 0] - 300.0) / 500.0
    assert abs(theta - np.exp(-3 * bi_r * fo)) < 1e-8
    radial = _one_sphere("radial", bi_r, shells=8)
    radial.run(5000)
    theta_r = (radial.thermal.snapshot_fields(radial)["T_vol"][0] - 300.0) / 500.0
    assert abs(theta_r - theta) < 1e-7       # at small Bi the shells stay uniform


def test_huge_biot_and_long_steps_stay_monotone_and_bounded():
    """Bi = 1e3 with 0.5 s steps: implicit shells, no overshoot or oscillation."""
    sim = _one_sphere("radial", 1e3, shells=10, dt=1e-3)
    sim.thermal.dt = 0.5          # thermal step far beyond every time scale
    history = []
    for _ in range(40):
        sim.thermal.step(sim)
        history.append(sim.thermal.T[0].copy())
    history = np.array(history)
    assert np.all(np.isfinite(history))
    assert np.all((history >= 300.0 - 1e-9) & (history <= 800.0 + 1e-9))
    assert np.all(np.diff(history, axis=0) <= 1e-12)          # every shell only cools
    assert np.all(np.diff(history[-1]) <= 1e-12)              # hottest at the centre


def _pair(distance, model="lumped", conductivity=LAM):
    d = 2 * R
    tables = {"particles": {"count": 2, "diameter": d, "density": RHO, "arrangement": "lattice"},
              "box": {"boundary": "periodic", "size": [0.1, 0.1, 0.1]},
              "contact": {"stiffness": 1e-9, "friction": 0.0},
              "integration": {"time_step": 0.01},
              "thermal": {"model": model, "conductivity": conductivity, "heat_capacity": CP,
                          "heat_transfer_coefficient": 0.0, "fluid_temperature": 300.0,
                          "initial_temperature": 300.0, "coupling_interval": 1}}
    sim = simulation(tables, x=[[0.05, 0.05, 0.05], [0.05 + distance, 0.05, 0.05]], v=[[0.0] * 3] * 2,
                     radius=[R, R])
    o = np.argsort(sim.state.ids)
    sim.thermal.T[o[0], :] = 400.0
    sim.thermal.T_surface[o[0]] = 400.0
    return sim, o


def test_two_particles_in_contact_relax_with_the_two_body_time_constant():
    overlap = 0.02 * 2 * R
    sim, o = _pair(2 * R - overlap)
    a2 = R ** 2 - (R - overlap / 2) ** 2
    G = 2 * LAM * np.sqrt(np.pi * a2)
    C = RHO * CP * 4 / 3 * np.pi * R ** 3
    tau = C / (2 * G)                                   # dT(t) = dT0 exp(-t / tau)
    steps = int(2 * tau / sim.thermal.dt)
    sim.run(steps)
    T = sim.thermal.T[o, 0]
    measured_tau = -sim.time / np.log((T[0] - T[1]) / 100.0)
    assert abs(measured_tau / tau - 1) < 0.01
    assert abs(T.mean() - 350.0) < 1e-9                 # the heat went from one to the other


def test_energy_budget_closes_in_a_sheared_box_with_regions_and_transfer():
    tables = {"particles": {"volume_fraction": 0.58, "diameter": 1e-3, "density": 2500.0, "seed": 5},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [7, 9, 7]},
              "shear": {"rate": 10.0, "gdot_star": 0.05},
              "contact": {"friction": 0.3},
              "thermal": {"model": "radial", "shells": 5, "peclet": 1.0, "conductivity": 1.0, "biot": 1.0,
                          "top_temperature": 400.0, "bottom_temperature": 300.0, "fixed_region_thickness": 1.5e-3},
              "output": {"series_interval": 50}}
    sim = simulation(tables)
    rows = []
    for _ in range(12):
        sim.run(100)
        rows.append(sim.sample())
    first_e = sim.thermal.energy0
    e = np.array([r["thermal_energy"] for r in rows])
    budget = np.array([-r["thermal_energy_transferred"] + r["thermal_energy_boundary"] for r in rows])
    exchanged = abs(rows[-1]["thermal_energy_transferred"]) + abs(rows[-1]["thermal_energy_boundary"])
    assert exchanged > 1e-6 * first_e                    # heat did flow
    assert np.all(np.abs((e - first_e) - budget) <= 1e-9 * first_e)
    assert sim.thermal.steps > 10 and rows[-1]["n_region_b"] > 0
    T = sim.thermal.T[:sim.state.n_owned]
    assert T.min() >= 300.0 - 1e-9 and T.max() <= 400.0 + 1e-9    # maximum principle
    # the held regions are searched only among the rows near them (fixed at rebuilds):
    # after the last thermal step every particle in a region is at its temperature
    n, height = sim.state.n_owned, sim.box.lengths[1]
    y = np.mod(sim.state.x[:n, 1], height)
    bottom, top = y < 1.5e-3, y >= height - 1.5e-3
    assert sim.nlist.builds > 3 and bottom.sum() > 10 and top.sum() > 10 and sim.step_count % sim.thermal.interval == 0
    assert np.all(T[bottom] == 300.0) and np.all(T[top] == 400.0)
    assert np.all(sim.thermal.T_surface[:n][bottom] == 300.0) and np.all(sim.thermal.T_surface[:n][top] == 400.0)


def _chain_bed(biot, layers=9):
    """A simple-cubic bed squeezed by 1 % (six contacts each, forces balanced) between
    held layers at y = 0 and y = H: a static bed (Fig. 3.5 and the cooled fin, 3.25)."""
    d = 2 * R
    s = 0.99 * d
    n = (4, layers, 4)
    grid = np.stack(np.meshgrid(*[(np.arange(k) + 0.5) * s for k in n], indexing="ij"), -1).reshape(-1, 3)
    tables = {"particles": {"count": len(grid), "diameter": d, "density": RHO, "arrangement": "lattice"},
              "box": {"boundary": "periodic", "size": [k * s for k in n]},
              "contact": {"stiffness": 1e3, "friction": 0.0},
              "thermal": {"model": "lumped", "conductivity": LAM, "heat_capacity": 1.0,
                          "biot": biot, "top_temperature": 400.0, "bottom_temperature": 300.0,
                          "fluid_temperature": 350.0, "fixed_region_thickness": 0.9 * s}}
    return simulation(tables, x=grid, v=np.zeros_like(grid), radius=np.full(len(grid), R)), s


def _layer_means(sim, s, layers):
    T = sim.thermal.T[:sim.state.n_owned, 0]
    k = np.floor(sim.state.x[:sim.state.n_owned, 1] / s).astype(int) % layers
    return np.array([T[k == j].mean() for j in range(layers)])


@pytest.mark.parametrize("biot", [0.0, 2.0])
def test_static_bed_reaches_the_linear_or_fin_profile(biot):
    layers = 9
    sim, s = _chain_bed(biot, layers)
    # the bed is static: thermal steps alone, 0.01 s each (below the coupling limit C/(6 G) = 0.035 s)
    sim.thermal.dt = 0.01
    for _ in range(3000):
        sim.thermal.step(sim)
    profile = _layer_means(sim, s, layers)
    theta = profile - 350.0
    if biot == 0.0:
        expected = 300.0 + 100.0 * np.arange(layers) / (layers - 1)        # linear (Fig. 3.5)
        assert np.allclose(profile, expected, atol=1e-3)
        # q_cond, the volume average over region B, is the heat current per column / area
        a2 = R ** 2 - (0.495 * 2 * R) ** 2
        G = 2 * LAM * np.sqrt(np.pi * a2)
        row = sim.sample()
        assert row["q_cond"][1] == pytest.approx(-G * (100.0 / (layers - 1)) / s ** 2, rel=1e-3)
        assert abs(row["q_cond"][0]) < 1e-9 * abs(row["q_cond"][1])
        assert row["q_ref"] == pytest.approx(-LAM * 100.0 / (layers * s - 2 * 0.9 * s))
    else:
        # discrete fin: G (t[k+1] - 2 t[k] + t[k-1]) = alpha A t[k]  ->  t[k] = c1 r^k + c2 r^-k
        a2 = R ** 2 - (0.495 * 2 * R) ** 2
        G = 2 * LAM * np.sqrt(np.pi * a2)
        H = biot * LAM / (2 * R) * 4 * np.pi * R ** 2
        r = 1 + H / (2 * G) + np.sqrt((1 + H / (2 * G)) ** 2 - 1)
        k = np.arange(layers)
        A = np.array([[1.0, 1.0], [r ** (layers - 1), r ** -(layers - 1.0)]])
        c1, c2 = np.linalg.solve(A, [-50.0, 50.0])
        assert np.allclose(theta, c1 * r ** k + c2 * r ** -k, atol=1e-3)
        assert abs(theta[layers // 2]) < 5.0          # the middle sits near the fluid


@pytest.mark.parametrize("pe,bi", [(1e-2, 0.0), (1e-2, 1e3), (1e2, 0.0), (1e2, 1e3)])
def test_extremes_of_pe_and_bi_stay_bounded(pe, bi):
    tables = {"particles": {"volume_fraction": 0.55, "diameter": 1e-3, "density": 2500.0, "seed": 3},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [6, 8, 6]},
              "shear": {"rate": 10.0, "gdot_star": 0.05},
              "thermal": {"model": "radial", "shells": 10, "peclet": pe, "conductivity": 1.0, "biot": bi,
                          "top_temperature": 400.0, "bottom_temperature": 300.0,
                          "initial_temperature": 320.0, "fixed_region_thickness": 1.2e-3}}
    sim = simulation(tables)
    sim.run(600)
    T = sim.thermal.T[:sim.state.n_owned]
    assert np.all(np.isfinite(T)) and sim.thermal.steps >= 1
    assert T.min() >= 300.0 - 1e-9 and T.max() <= 400.0 + 1e-9


def test_nusselt_correlations():
    from thermal.setup import nusselt
    re, pr = 100.0, 0.7
    assert nusselt("ranz_marshall", re, pr, 1.0) == pytest.approx(2 + 0.6 * re ** 0.5 * pr ** (1 / 3))
    # Gunn (1978): denser beds transfer more at the same Reynolds number
    assert nusselt("gunn", re, pr, 0.4) > nusselt("gunn", re, pr, 0.9)
    tables = {"particles": {"volume_fraction": 0.5, "diameter": 1e-3, "density": 2500.0, "seed": 3},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [6, 8, 6]},
              "shear": {"rate": 10.0, "gdot_star": 0.05},
              "thermal": {"model": "lumped", "conductivity": 1.0, "peclet": 1.0, "nusselt": "gunn",
                          "fluid_conductivity": 0.026, "fluid_density": 1.2, "fluid_viscosity": 1.8e-5,
                          "fluid_heat_capacity": 1005.0, "slip_velocity": 1.0, "fluid_temperature": 300.0,
                          "initial_temperature": 350.0, "coupling_interval": 5}}
    sim = simulation(tables)
    th = sim.scene.derived.thermal
    alpha = sim.thermal.alpha(sim.state, sim.state.n_owned, sim.thermal.local_volume_fraction(sim.state, sim.box, sim.domain))
    expected_mean = nusselt("gunn", th.reynolds, th.prandtl, 0.5) * 0.026 / 1e-3
    assert abs(np.mean(alpha) / expected_mean - 1) < 0.1          # local fractions scatter about 0.5
    sim.run(200)
    T = sim.thermal.T[:sim.state.n_owned]
    assert np.all((T > 300.0) & (T < 350.0))                        # cooling towards the fluid


def test_a_particle_on_a_hot_wall_heats_with_the_wall_contact_time_constant():
    gap = 0.98 * R
    tables = {"particles": {"count": 1, "diameter": 2 * R, "density": RHO, "arrangement": "lattice"},
              "box": {"boundary": "walls", "size": [0.05, 0.05, 0.05]},
              "contact": {"stiffness": 1e-9, "friction": 0.0}, "integration": {"time_step": 0.01},
              "thermal": {"model": "lumped", "conductivity": LAM, "heat_capacity": CP,
                          "heat_transfer_coefficient": 0.0, "top_temperature": 300.0,
                          "bottom_temperature": 400.0, "initial_temperature": 300.0, "coupling_interval": 1}}
    sim = simulation(tables, x=[[0.025, gap, 0.025]], v=[[0.0] * 3], radius=[R])
    G = 2 * LAM * np.sqrt(np.pi * (R ** 2 - gap ** 2))
    tau = RHO * CP * 4 / 3 * np.pi * R ** 3 / G
    sim.run(int(tau / 0.01))
    T = sim.thermal.T[0, 0]
    assert abs(-sim.time / np.log((400.0 - T) / 100.0) / tau - 1) < 0.01
    row = sim.sample()
    assert row["thermal_energy"] - sim.thermal.energy0 == pytest.approx(row["thermal_energy_boundary"], rel=1e-9)


def test_count_weighted_time_average():
    from thermal.model import count_weighted_mean
    q = np.array([[1.0, 2.0, 0.0], [3.0, 6.0, 0.0]])
    assert np.allclose(count_weighted_mean(q, [1, 3]), [2.5, 5.0, 0.0])      # (1*1 + 3*3) / 4


def test_branch_weight_in_region_b_does_not_depend_on_which_end_is_first():
    """A branch across the periodic y face lies partly in B's image: both ends give
    the same weight, and it equals the measured length inside B (0 .. 10 box)."""
    from thermal.kernels import branch_share_in_region
    height, b_lo, b_hi = 10.0, 1.0, 9.0
    # from y = 0.5 down across the face to y = -1.5 (= 8.5): 0.5 of its 2.0 in B
    assert branch_share_in_region(0.5, 2.0, height, b_lo, b_hi) == pytest.approx(0.25, abs=1e-15)
    assert branch_share_in_region(8.5, -2.0, height, b_lo, b_hi) == pytest.approx(0.25, abs=1e-15)
    assert branch_share_in_region(5.0, 1.0, height, b_lo, b_hi) == 1.0
    assert branch_share_in_region(9.5, 0.4, height, b_lo, b_hi) == 0.0


def _standalone_contact_heat(sim):
    """thermal.kernels.contact_heat over the simulation's list: (q, conductance, flux)."""
    from pdem.box import image_shifts
    from thermal.kernels import contact_heat
    st, th = sim.state, sim.thermal
    q, g, flux = np.zeros(st.n_owned), np.zeros(st.n_owned), np.zeros(3)
    shifts = np.empty((27, 3))
    image_shifts(sim.box.lengths, sim.pair_offset, shifts)
    contact_heat(st.x, st.radius, st.n_owned, sim.nlist.start, sim.nlist.partners, sim.nlist.images, shifts,
                 th.T_surface, th.lam, q, g, th.height, *th.region_bounds(), flux)
    return q, g, flux


def test_contact_heat_of_the_force_pass_equals_its_own_walk_of_the_list():
    """The force pass computes contact conduction where the pair geometry is; the
    standalone walk (thermal.kernels.contact_heat) is the reference: same heat into
    each particle, same conductances, same region-B flux, to round-off (1e-12)."""
    tables = {"particles": {"volume_fraction": 0.6, "density": 2500.0, "seed": 9,
                            "size_distribution": "uniform", "min_diameter": 0.7e-3, "max_diameter": 1.4e-3},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [6, 8, 6]},
              "shear": {"rate": 10.0, "gdot_star": 0.05},
              "thermal": {"model": "lumped", "peclet": 1.0, "conductivity": 1.0, "biot": 1.0, "coupling_interval": 1,
                          "top_temperature": 400.0, "bottom_temperature": 300.0, "fixed_region_thickness": 1.5e-3}}
    sim = simulation(tables)
    sim.run(50)
    th, st = sim.thermal, sim.state
    th.T_surface[:] = np.random.default_rng(3).uniform(300.0, 400.0, len(th.T_surface))
    targets = th.contact_heat_targets(sim)
    assert targets is not None                     # coupling_interval 1: every force pass takes heat
    sim.compute_forces(with_stress=True)           # the flux is a diagnostic of sampled steps
    q_fused, g_fused = th._contact
    flux_fused = th.flux_cond.copy()
    n = st.n_owned
    q, g, flux = _standalone_contact_heat(sim)
    assert np.count_nonzero(g) > n // 2            # most particles touch one
    scale = np.abs(q).max()
    np.testing.assert_allclose(q_fused, q, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(g_fused, g, rtol=1e-12)
    np.testing.assert_allclose(flux_fused, flux, rtol=1e-12, atol=1e-12 * np.abs(flux).max())
    assert abs(np.sum(q)) <= 1e-12 * np.sum(np.abs(q))        # pairwise: what one loses the other gains


def test_a_sampled_step_between_thermal_steps_gets_the_flux_and_leaves_the_heat():
    """coupling_interval 4: the force pass of a sampled step that ends no thermal step
    still computes the conductive flux over region B (the sample's, like the stress; the
    standalone walk is the reference), and hands no heat to a thermal step; an unsampled
    one computes neither."""
    tables = {"particles": {"volume_fraction": 0.6, "density": 2500.0, "seed": 4, "diameter": 1e-3},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [6, 8, 6]},
              "shear": {"rate": 10.0, "gdot_star": 0.05},
              "thermal": {"model": "radial", "shells": 3, "peclet": 1.0, "conductivity": 1.0, "biot": 1.0,
                          "coupling_interval": 4, "top_temperature": 400.0, "bottom_temperature": 300.0,
                          "fixed_region_thickness": 1.5e-3}}
    sim = simulation(tables)
    sim.run(41)                                    # the next step, 42, ends no thermal step
    th = sim.thermal
    th.T_surface[:] = np.random.default_rng(5).uniform(300.0, 400.0, len(th.T_surface))
    th.flux_cond[:] = np.nan
    sim.compute_forces(with_stress=False)
    assert th._contact is None and np.all(np.isnan(th.flux_cond))
    sim.compute_forces(with_stress=True)
    assert th._contact is None
    _, _, flux = _standalone_contact_heat(sim)
    assert np.abs(flux).max() > 0.0
    np.testing.assert_allclose(th.flux_cond, flux, rtol=1e-12, atol=1e-12 * np.abs(flux).max())


@pytest.mark.parametrize("r_i, r_j, d", [(1.0, 1.0, 1.9), (1.0, 0.3, 1.2), (0.2, 1.0, 1.1), (1.0, 0.3, 0.5)])
def test_contact_conductance_is_that_of_the_overlap_circle(r_i, r_j, d):
    """G = 2 lambda sqrt(pi a^2): a from the two circles' intersection (the chord of
    the lens, by Heron on the triangle of centres and a rim point); one sphere
    inside the other: its own cross-section."""
    from thermal.kernels import contact_conductance
    if d <= abs(r_i - r_j):
        a = min(r_i, r_j)
    else:
        s = 0.5 * (r_i + r_j + d)
        a = 2.0 * np.sqrt(s * (s - r_i) * (s - r_j) * (s - d)) / d     # the triangle's height on d
    assert contact_conductance(d * d, r_i, r_j, 2.5) == pytest.approx(2.0 * 2.5 * np.sqrt(np.pi) * a, rel=1e-12)


@pytest.mark.parametrize("shells", [1, 10])
def test_shared_shell_factors_give_the_per_particle_step(shells):
    """ThermalModel.factors keeps one elimination per class of equal (radius, rho c,
    alpha), and blocks of one class run across particles: a step with the class table
    equals the step with every particle's own factors to round-off (the two paths fuse
    different multiply-adds), for one class (monodisperse), a few, and none shared;
    lumped (one shell): both equal backward Euler of C dT/dt = q - alpha A (T - T_f)
    written out, and the returned heat to the fluid its sum."""
    from thermal.kernels import advance_shells, lumped_factors, shell_factors
    rng = np.random.default_rng(4)
    n, lam, dt, T_f = 600, 1.3, 1e-3, 290.0

    def make(count, radii, rho_c, alpha):
        if shells == 1:
            return np.empty((0, 1, 4)), lumped_factors(count, radii, rho_c, alpha, dt)
        return shell_factors(count, shells, radii, rho_c, lam, alpha, dt)

    for radii in (np.full(n, 5e-4), rng.choice([3e-4, 5e-4, 8e-4], n), rng.uniform(3e-4, 8e-4, n)):
        rho_c = np.full(n, 2.0e6)
        alpha = 300.0 * (5e-4 / radii)              # depends on size, as the correlations do
        own = make(n, radii, rho_c, alpha)
        classes, index = np.unique(np.stack([radii, rho_c, alpha], axis=1), axis=0, return_inverse=True)
        c_radius, c_rho_c, c_alpha = (np.ascontiguousarray(classes[:, k]) for k in range(3))
        shared = make(len(classes), c_radius, c_rho_c, c_alpha)
        T0 = 300.0 + 50.0 * rng.random((n, shells))
        q = rng.normal(0.0, 1e-3, n)
        results = []
        for factors, which in ((own, np.empty(0, dtype=np.int32)), (shared, index.reshape(-1).astype(np.int32))):
            T, surface, response = T0.T.copy(), np.empty(n), np.empty(n)
            total = advance_shells(T, n, T_f, q, *factors, which, surface,
                                   response, np.zeros(n), np.empty(0), np.empty(0), np.empty(0), False)
            results.append((T.T, surface, response, total))
        for a, b in zip(*results):
            assert np.allclose(a, b, rtol=1e-13, atol=0.0)
        assert np.ptp(results[0][0]) > 1.0            # the step did move temperatures apart
        if shells == 1:
            capacity_rate = rho_c * 4.0 / 3.0 * np.pi * radii ** 3 / dt
            h_area = alpha * 4.0 * np.pi * radii ** 2
            expected = (capacity_rate * T0[:, 0] + q + h_area * T_f) / (capacity_rate + h_area)
            T, surface, response, total = results[1]
            np.testing.assert_allclose(T[:, 0], expected, rtol=1e-13)
            np.testing.assert_array_equal(surface, T[:, 0])
            np.testing.assert_allclose(response, 1.0 / (capacity_rate + h_area), rtol=1e-13)
            assert total == pytest.approx(np.sum(h_area * (expected - T_f)), rel=1e-11)


@pytest.mark.parametrize("model", ["lumped", "radial"])
def test_the_step_from_kept_arguments_is_the_general_step(model):
    """With coupling_interval = 1 a thermal step that needs only its kernels runs from
    their arguments kept per layout (the lumped model holding its regions inside its
    blocks): the same temperatures and budgets to the bit as the general step, across
    rebuilds (each a new layout) and sampled steps."""
    tables = {"particles": {"volume_fraction": 0.58, "diameter": 1e-3, "density": 2500.0, "seed": 5},
              "box": {"boundary": "lees_edwards", "size_in_diameters": [7, 9, 7]},
              "shear": {"rate": 10.0, "gdot_star": 0.05},
              "contact": {"friction": 0.3},
              "thermal": {"model": model, **({"shells": 5} if model == "radial" else {}), "peclet": 1.0, "conductivity": 1.0, "biot": 1.0,
                          "top_temperature": 400.0, "bottom_temperature": 300.0, "fixed_region_thickness": 1.5e-3,
                          "coupling_interval": 1}}
    kept, general = simulation(tables), simulation(tables)
    general.thermal._kept_arguments = lambda sim: None
    for _ in range(4):
        kept.run(60)
        general.run(60)
        kept.step(with_stress=True)
        general.step(with_stress=True)
    assert kept.nlist.builds > 2 and kept.thermal.boundary != 0.0
    assert np.array_equal(kept.thermal.T_shells, general.thermal.T_shells)
    assert np.array_equal(kept.thermal.T_surface[:kept.state.n_owned], general.thermal.T_surface[:general.state.n_owned])
    for name in ("boundary", "transferred", "q_trans_local"):
        assert getattr(kept.thermal, name) == getattr(general.thermal, name)
    assert np.array_equal(kept.thermal.flux_cond, general.thermal.flux_cond)


@pytest.mark.parametrize("classes", [1, 2])
def test_the_lumped_update_holds_its_regions_as_hold_regions_does(classes):
    """advance_lumped holds its regions by per-particle codes made per layout, those of
    the rows within half a skin of a region's edge (or of the periodic face y = 0 = H)
    set again from their centres at every step: after moves of up to half a skin in y,
    some across the edges and across y = 0, the same temperatures to the bit as the
    update followed by hold_regions over the rows near the regions, the same heat to the
    fluid, and the same energy the held rows took (to round-off: C/dt * dt)."""
    from thermal.kernels import advance_lumped, hold_codes, hold_regions, lumped_factors, rows_near_regions
    rng = np.random.default_rng(7)
    n, height, thickness, skin, dt = 4000, 10.0, 1.5, 0.2, 1e-3
    x = rng.uniform(0.0, 1.0, (n, 3)) * [8.0, height, 8.0]
    radius = np.full(n, 0.5) if classes == 1 else rng.choice([0.4, 0.6], n)
    rho_c = np.full(n, 2.0e6)
    rows = rows_near_regions(x, n, height, thickness + skin)
    codes, band = hold_codes(x, rows, n, height, thickness, 0.5 * skin)
    layout_codes = codes.copy()
    x[:, 1] += rng.uniform(-0.49, 0.49, n) * skin          # between rebuilds: not wrapped
    table = lumped_factors(n, radius, rho_c, np.full(n, 50.0), dt)
    lumped, factor_class = (table[:1], np.zeros(0, dtype=np.int64)) if classes == 1 else (table, np.zeros(0, dtype=np.int64))
    T0 = rng.uniform(290.0, 310.0, (1, n))
    q0, g0 = rng.normal(0.0, 1e-3, n), rng.uniform(0.0, 1e-2, n)
    runs = []
    for held in (True, False):
        T, q, g, surface = T0.copy(), q0.copy(), g0.copy(), np.zeros(n)
        args = (codes, band, x) if held else (np.zeros(0, dtype=np.uint8), np.zeros(0, dtype=np.int64), np.zeros((0, 3)))
        transferred, raised = advance_lumped(T, n, 300.0, q, lumped, factor_class, surface, np.empty(0), g,
                                             1.0 / (table[:1, 0] * dt), np.zeros(2), True, *args, height, thickness,
                                             280.0, 320.0)
        added = raised * dt if held else hold_regions(T, rows, x, radius, rho_c, height, thickness, 280.0, 320.0, surface)
        runs.append((T, surface, transferred, added))
    (T_a, s_a, tr_a, add_a), (T_b, s_b, tr_b, add_b) = runs
    assert np.array_equal(T_a, T_b) and np.array_equal(s_a, s_b) and tr_a == tr_b
    assert add_a == pytest.approx(add_b, rel=1e-12) and abs(add_a) > 0.0
    assert np.count_nonzero(codes != layout_codes) > 10             # codes the band rows changed
    crossed = (layout_codes == 1) & (codes == 2)                    # across y = 0 = H: bottom to top
    assert crossed.any() and np.all(T_a[0, crossed] == 320.0)
