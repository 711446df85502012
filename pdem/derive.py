"""Quantities derived from a validated scene: sizes, counts, contact parameters, dt, groups."""
import math
import os
from types import SimpleNamespace

import numpy as np

from . import contact_law
from .errors import InputFileError, SceneError
from .ids import ID_LIMIT
from .packing import draw_diameters
from .particles import StartFile

# particles.overlap_tolerance when not given: generated packings are made to it; saved
# states of dense sheared flow (pdem results, LAMMPS data) carry real contact overlaps
OVERLAP_TOLERANCE_PACKING = 1e-3
OVERLAP_TOLERANCE_FILE = 0.05


def _size_moments(p):
    """(mean d, mean d^3, smallest d, largest d) of the requested size distribution."""
    kind = p.size_distribution
    def need(*keys):
        for k in keys:
            if getattr(p, k) is None:
                raise SceneError(f"particles.{k}", None, f"required with size_distribution = {kind!r}")
    def refuse(*keys):
        for k in keys:
            if getattr(p, k) is not None:
                raise SceneError(f"particles.{k}", getattr(p, k), f"not used with size_distribution = {kind!r}; remove it")
    if kind == "monodisperse":
        need("diameter")
        refuse("min_diameter", "max_diameter", "lognormal_sigma", "diameters", "number_fractions")
        d = p.diameter
        return d, d ** 3, d, d
    if kind == "uniform":
        need("min_diameter", "max_diameter")
        refuse("diameter", "lognormal_sigma", "diameters", "number_fractions")
        a, b = p.min_diameter, p.max_diameter
        if b < a:
            raise SceneError("particles.max_diameter", b, f"must be >= min_diameter = {a}")
        return 0.5 * (a + b), (b ** 4 - a ** 4) / (4 * (b - a)) if b > a else a ** 3, a, b
    if kind == "lognormal":
        need("diameter", "lognormal_sigma")
        refuse("min_diameter", "max_diameter", "diameters", "number_fractions")
        d, s = p.diameter, p.lognormal_sigma
        return d * math.exp(0.5 * s * s), d ** 3 * math.exp(4.5 * s * s), d * math.exp(-3 * s), d * math.exp(3 * s)
    need("diameters", "number_fractions")
    refuse("diameter", "min_diameter", "max_diameter", "lognormal_sigma")
    ds, fs = np.array(p.diameters), np.array(p.number_fractions)
    if len(ds) != len(fs):
        raise SceneError("particles.number_fractions", p.number_fractions, f"needs one entry per diameter ({len(ds)})")
    fs = fs / fs.sum()
    return float(fs @ ds), float(fs @ ds ** 3), float(ds.min()), float(ds.max())


def derive(scene, comm=None):
    """comm: the ranks deriving together (their root scans a particle file: decomposition.on_root)."""
    p, b, s, c, it = scene.particles, scene.box, scene.shear, scene.contact, scene.integration
    d = SimpleNamespace()

    # --- particle sizes and the start-state file
    # resolved here, so the packing and the file check read one value; never above the
    # health guard's limit, which would stop the run at its first step
    guard = it.max_overlap
    if p.overlap_tolerance is None:
        default = OVERLAP_TOLERANCE_FILE if p.arrangement == "file" else OVERLAP_TOLERANCE_PACKING
        p.overlap_tolerance = min(default, guard)
    elif p.overlap_tolerance > guard:
        raise SceneError("particles.overlap_tolerance", p.overlap_tolerance,
                         f"above integration.max_overlap = {guard:g}, which would stop the run at its first step; "
                         "raise integration.max_overlap too")
    d.overlap_tolerance = p.overlap_tolerance
    if p.arrangement == "file":
        if p.file is None:
            raise SceneError("particles.file", None, "required with arrangement = 'file'")
        for key in ("diameter", "min_diameter", "max_diameter", "lognormal_sigma", "diameters", "number_fractions", "count", "volume_fraction"):
            if getattr(p, key) is not None:
                raise SceneError(f"particles.{key}", getattr(p, key), "comes from particles.file; remove it")
        if p.size_distribution != "monodisperse":
            raise SceneError("particles.size_distribution", p.size_distribution, "comes from particles.file; remove it")
        path = p.file if os.path.isabs(p.file) else os.path.join(scene.source_dir, p.file)
        start = _from_file(p, lambda: StartFile.scan(path), comm, StartFile.summary)
        scene.initial_state = start
        d.mean_diameter, mean_d3 = start.mean_diameter, start.mean_d3
        d.min_diameter, d.max_diameter = start.min_diameter, start.max_diameter
        if p.density is None and start.density is None:
            raise SceneError("particles.density", None, "required: the particle file gives no density")
        d.density = p.density if p.density is not None else start.density
    else:
        if p.file is not None:
            raise SceneError("particles.file", p.file, "only used with arrangement = 'file'")
        d.mean_diameter, mean_d3, d.min_diameter, d.max_diameter = _size_moments(p)
        if p.density is None:
            raise SceneError("particles.density", None, "required: particle density rho_p in kg/m^3")
        d.density = p.density

    # --- box
    if (b.size is None) == (b.size_in_diameters is None):
        file_box = scene.initial_state.box if scene.initial_state is not None else None
        if b.size is None and b.size_in_diameters is None and file_box is not None:
            d.box = [float(v) for v in file_box]
        else:
            raise SceneError("box.size", b.size, "give exactly one of box.size [m] or box.size_in_diameters")
    else:
        d.box = b.size if b.size is not None else [v * d.mean_diameter for v in b.size_in_diameters]
    volume = d.box[0] * d.box[1] * d.box[2]

    # --- count and volume fraction
    mean_volume = math.pi / 6.0 * mean_d3
    if p.arrangement == "file":
        d.n_particles = scene.initial_state.n
        d.volume_fraction = d.n_particles * mean_volume / volume
    else:
        if (p.count is None) == (p.volume_fraction is None):
            raise SceneError("particles.count", p.count, "give exactly one of particles.count or particles.volume_fraction")
        rng = np.random.default_rng([p.seed, 0])     # sizes: their own stream of the seed
        if p.count is not None:
            # refused before anything is drawn: ids must stay below ID_LIMIT, and no
            # draw of the sizes can pack more than phi = 0.64 of the smallest ones
            if p.count >= ID_LIMIT:
                raise SceneError("particles.count", p.count, f"at most {ID_LIMIT - 1} particles are supported (ids below 2**31)")
            lowest = p.count * math.pi / 6.0 * d.min_diameter ** 3 / volume
            if lowest > 0.64:
                raise SceneError("particles.count", p.count, f"gives volume fraction at least {lowest:.3g}; at most 0.64 can be packed")
            diameters = draw_diameters(p, p.count, rng)
        else:
            # draw until the solid volume reaches the target (exact phi for any distribution)
            expected = p.volume_fraction * volume / mean_volume
            if not expected < ID_LIMIT:
                raise SceneError("particles.volume_fraction", p.volume_fraction,
                                 f"gives about {expected:.3g} particles in this box; at most {ID_LIMIT - 1} are supported "
                                 "(ids below 2**31): shrink the box or lower the volume fraction")
            guess = int(1.2 * expected) + 10
            diameters = draw_diameters(p, guess, rng)
            solid = np.cumsum(np.pi / 6.0 * diameters ** 3)
            n = max(1, int(np.searchsorted(solid, p.volume_fraction * volume * (1 + 1e-12), side="right")))
            diameters = diameters[:n]
        scene.diameters = diameters
        d.n_particles = len(diameters)
        d.volume_fraction = float(np.sum(np.pi / 6.0 * diameters ** 3) / volume)
        d.min_diameter, d.max_diameter = float(diameters.min()), float(diameters.max())
        if d.volume_fraction > 0.64:
            raise SceneError("particles.count", d.n_particles, f"gives volume fraction {d.volume_fraction:.3f}; at most 0.64 can be packed")

    # --- shear rate, stiffness and gdot* (any two give the third)
    walls = b.boundary == "walls"
    rate = s.rate
    if s.wall_velocity is not None:
        if not walls:
            raise SceneError("shear.wall_velocity", s.wall_velocity, "only used with box.boundary = 'walls'")
        if rate is not None:
            raise SceneError("shear.wall_velocity", s.wall_velocity, "give shear.rate or shear.wall_velocity, not both")
        rate = 2.0 * s.wall_velocity / d.box[1]
    if b.boundary == "periodic" and (rate or 0.0) != 0.0:
        raise SceneError("shear.rate", rate, "a periodic box is not sheared; use box.boundary = 'lees_edwards' or 'walls'")
    dens, dm = d.density, d.mean_diameter
    given = [rate is not None, c.stiffness is not None, s.gdot_star is not None]
    if sum(given) == 3:
        raise SceneError("shear.gdot_star", s.gdot_star, "over-determined: give two of shear.rate, contact.stiffness, shear.gdot_star")
    if c.stiffness is None:
        if s.gdot_star is None or rate is None or rate == 0.0:
            raise SceneError("contact.stiffness", None, "required, or give shear.rate and shear.gdot_star to derive it")
        k_n = dens * rate ** 2 * dm ** 3 / s.gdot_star ** 2
    else:
        k_n = c.stiffness
        if rate is None:
            if s.gdot_star is not None:
                rate = s.gdot_star * math.sqrt(k_n / dens) / dm ** 1.5
            else:
                rate = 0.0
    d.shear_rate = rate
    d.wall_velocity = 0.5 * rate * d.box[1] if walls else 0.0
    d.gdot_star = rate * dm ** 1.5 / math.sqrt(k_n / dens)
    d.k_n = k_n
    d.k_t = c.tangential_stiffness_ratio * k_n
    d.damping_ratio = contact_law.damping_ratio(c.restitution)
    m_mean = dens * math.pi / 6.0 * dm ** 3
    m_small = dens * math.pi / 6.0 * d.min_diameter ** 3
    d.m_eff = 0.5 * m_mean
    d.eta_n = contact_law.normal_damping(k_n, d.m_eff, d.damping_ratio)
    d.eta_t = c.tangential_damping_ratio * d.eta_n
    d.t_contact = contact_law.contact_duration(k_n, d.m_eff, d.damping_ratio)
    d.t_contact_min = contact_law.contact_duration(k_n, 0.5 * m_small, d.damping_ratio)
    if it.time_step is not None:
        if it.time_step > d.t_contact_min / 5.0:
            raise SceneError("integration.time_step", it.time_step,
                             f"must be at most t_contact/5 = {d.t_contact_min / 5.0:.4g} s to resolve contacts")
        d.dt = it.time_step
    else:
        d.dt = d.t_contact_min / it.steps_per_contact
    d.wall_friction = c.wall_friction if c.wall_friction is not None else c.friction

    # --- neighbour search and halo
    d.skin = it.neighbour_skin * dm
    d.cutoff = d.max_diameter + d.skin
    d.halo_width = d.cutoff          # contacts only; later models may widen it
    d.contact_halo_width = d.cutoff  # the ghosts that move every step
    periodic_axes = (0, 2) if walls else (0, 1, 2)
    for axis in periodic_axes:
        if d.box[axis] < 2.0 * d.cutoff:
            raise SceneError("box.size", d.box, f"every periodic edge must be at least 2 x (largest diameter + skin) = {2 * d.cutoff:.4g} m")
    if b.boundary == "lees_edwards" and d.box[1] < 3.0 * d.cutoff:
        raise SceneError("box.size", d.box, f"a Lees-Edwards box needs Ly >= 3 x (largest diameter + skin) = {3 * d.cutoff:.4g} m")
    if walls and d.box[1] < 2.0 * d.max_diameter:
        raise SceneError("box.size", d.box, f"the wall gap must hold at least two diameters ({2 * d.max_diameter:.4g} m)")
    if p.arrangement == "file":
        # each particle here; pairs (and ids repeated across chunks) where the slabs are
        # read, at the start: Simulation.check_start_file, or check_start_file below
        start = scene.initial_state
        problem = _from_file(p, lambda: start.placement_problem(d.box, walls, p.overlap_tolerance), comm)
        if problem:
            raise SceneError("particles.file", p.file, problem)
    from thermal.setup import derive_thermal
    d.thermal = derive_thermal(scene, d)
    rad = scene.radiation
    if rad.model != "none":
        if d.thermal is None:
            raise SceneError("radiation.model", rad.model, "needs a thermal model: set thermal.model = 'lumped' or 'radial'")
        d.halo_width = max(d.halo_width, rad.cutoff * d.max_diameter + d.skin)   # ghosts as deep as radiation reaches
        if d.thermal.top is not None and d.thermal.top != d.thermal.bottom:
            height_b = d.box[1] - 2 * d.thermal.region
            gradient = abs(d.thermal.top - d.thermal.bottom) / height_b
            d.pi2 = rad.emissivity * 5.670374419e-8 * d.thermal.top ** 4 / (d.thermal.conductivity * gradient)
        else:
            d.pi2 = None
    axis = scene.decomposition.axis
    if axis in ("x", "y") and b.boundary == "lees_edwards":
        raise SceneError("decomposition.axis", axis, "with Lees-Edwards slabs must be along z (the images across y "
                         "are displaced in x and must stay on the rank)")
    from decomposition import max_ranks
    d.max_ranks = max_ranks(d.box["xyz".index(axis)], d.halo_width)
    d.models = ["dem"]
    if walls:
        d.models.append("walls")
    if b.boundary == "lees_edwards":
        d.models.append("lees_edwards")
    if d.thermal is not None:
        d.models.append(f"thermal_{scene.thermal.model}")
    if scene.radiation.model != "none":
        d.models.append("radiation")
    scene.derived = d
    return d


def _from_file(p, read, comm, shared=None):
    """read() of the particle file on the root of comm, shared with every rank; a file
    that cannot be used is refused naming particles.file."""
    from decomposition import on_root
    try:
        return on_root(read, comm, shared)
    except InputFileError as err:
        raise SceneError("particles.file", p.file, str(err)) from None


def check_start_file(scene):
    """Refuse (SceneError naming particles.file) a start-state file whose pairs overlap
    beyond the tolerance or whose ids repeat: the checks a run makes on its slabs at the
    start, here on the whole file on this process (`pdem validate`)."""
    from .particles import check_placement, read_state_file
    p, d = scene.particles, scene.derived
    if p.arrangement != "file":
        return
    start = scene.initial_state
    state = start.whole
    if state is None:
        try:
            state = read_state_file(start.path)     # repeated ids: refused here
        except InputFileError as err:
            raise SceneError("particles.file", p.file, str(err)) from None
    problem = check_placement(state, d.box, scene.box.boundary == "walls", p.overlap_tolerance,
                              lees_edwards=scene.box.boundary == "lees_edwards")
    if problem:
        raise SceneError("particles.file", p.file, problem)


def info_dict(scene):
    """The object `pdem info --json` prints."""
    d = scene.derived
    return {
        "dt": d.dt,
        "t_contact": d.t_contact,
        "t_contact_min": d.t_contact_min,
        "k_n": d.k_n,
        "eta_n": d.eta_n,
        "k_t": d.k_t,
        "eta_t": d.eta_t,
        "m_eff": d.m_eff,
        "n_particles": d.n_particles,
        "box": d.box,
        "boundary": scene.box.boundary,
        "shear_rate": d.shear_rate,
        "wall_velocity": d.wall_velocity,
        "mean_diameter": d.mean_diameter,
        "density": d.density,
        "skin": d.skin,
        "halo_width": d.halo_width,
        "max_ranks": d.max_ranks,
        "steps": scene.integration.steps,
        "simulated_time": scene.integration.steps * d.dt,
        "models": d.models,
        "groups": {
            "phi": d.volume_fraction,
            "gdot_star": d.gdot_star,
            "restitution": scene.contact.restitution,
            "friction": scene.contact.friction,
            "box_in_diameters": [v / d.mean_diameter for v in d.box],
            "strain": scene.integration.steps * d.dt * d.shear_rate,
            **({"Pe": d.thermal.peclet, "Bi": d.thermal.biot,
                "Pi1": d.thermal.peclet / d.thermal.biot if d.thermal.biot > 0 else None}
               if d.thermal is not None else {}),
            **({"Pi2": d.pi2} if scene.radiation.model != "none" else {}),
        },
        **({"thermal": {"conductivity": d.thermal.conductivity, "heat_capacity": d.thermal.heat_capacity,
                        "heat_transfer_coefficient": d.thermal.alpha, "fluid_temperature": d.thermal.fluid,
                        "shells": d.thermal.shells, "coupling_interval": d.thermal.interval,
                        "thermal_step": d.thermal.dt, "coupling_limit_estimate": d.thermal.coupling_limit,
                        "t_conduction": d.thermal.t_conduction, "t_transfer": d.thermal.t_transfer}}
           if d.thermal is not None else {}),
    }
