"""Thermal quantities derived from a validated scene: conductivity, heat capacity and
transfer coefficient, dimensional or from the groups Pe and Bi; temperatures; the
thermal step (a whole number of DEM steps)."""
import math
from types import SimpleNamespace

from pdem.errors import SceneError

_THERMAL_ONLY = ("conductivity", "heat_capacity", "heat_transfer_coefficient", "peclet", "biot",
                 "fluid_temperature", "initial_temperature", "top_temperature", "bottom_temperature",
                 "coupling_interval", "fluid_conductivity", "fluid_density", "fluid_viscosity",
                 "fluid_heat_capacity", "slip_velocity")


def nusselt(kind, reynolds, prandtl, fluid_fraction):
    """Ranz-Marshall (single sphere) or Gunn (1978, fixed and fluidised beds)."""
    if kind == "ranz_marshall":
        return 2.0 + 0.6 * reynolds ** 0.5 * prandtl ** (1.0 / 3.0)
    e = fluid_fraction
    return ((7.0 - 10.0 * e + 5.0 * e * e) * (1.0 + 0.7 * reynolds ** 0.2 * prandtl ** (1.0 / 3.0))
            + (1.33 - 2.4 * e + 1.2 * e * e) * reynolds ** 0.7 * prandtl ** (1.0 / 3.0))


def derive_thermal(scene, d):
    t = scene.thermal
    if t.model == "none":
        for key in _THERMAL_ONLY:
            if getattr(t, key) is not None:
                raise SceneError(f"thermal.{key}", getattr(t, key), "is set but thermal.model = 'none'; "
                                 "choose thermal.model = 'lumped' or 'radial', or remove it")
        return None
    th = SimpleNamespace()
    rho, dm, gamma = d.density, d.mean_diameter, d.shear_rate
    lam, cp = t.conductivity, t.heat_capacity
    if t.peclet is not None:
        if gamma <= 0.0:
            raise SceneError("thermal.peclet", t.peclet, "needs a shear rate (Pe = (d/2)^2 gamma rho c_p / lambda)")
        if (lam is None) == (cp is None):
            raise SceneError("thermal.peclet", t.peclet, "give exactly one of thermal.conductivity and thermal.heat_capacity with it")
        if lam is None:
            lam = (dm / 2) ** 2 * gamma * rho * cp / t.peclet
        else:
            cp = t.peclet * lam / ((dm / 2) ** 2 * gamma * rho)
    elif lam is None or cp is None:
        raise SceneError("thermal.conductivity" if lam is None else "thermal.heat_capacity", None,
                         "required (or give thermal.peclet with the other one)")
    th.conductivity, th.heat_capacity = lam, cp
    th.nusselt = t.nusselt
    if t.nusselt == "fixed":
        for key in ("fluid_conductivity", "fluid_density", "fluid_viscosity", "fluid_heat_capacity", "slip_velocity"):
            if getattr(t, key) is not None:
                raise SceneError(f"thermal.{key}", getattr(t, key), "only used with a nusselt correlation")
        if t.biot is not None and t.heat_transfer_coefficient is not None:
            raise SceneError("thermal.biot", t.biot, "give thermal.biot or thermal.heat_transfer_coefficient, not both")
        alpha = t.biot * lam / dm if t.biot is not None else (t.heat_transfer_coefficient or 0.0)
    else:
        for key in ("fluid_conductivity", "fluid_density", "fluid_viscosity", "fluid_heat_capacity", "slip_velocity"):
            if getattr(t, key) is None:
                raise SceneError(f"thermal.{key}", None, f"required with thermal.nusselt = {t.nusselt!r}")
        for key in ("biot", "heat_transfer_coefficient"):
            if getattr(t, key) is not None:
                raise SceneError(f"thermal.{key}", getattr(t, key), f"comes from thermal.nusselt = {t.nusselt!r}; remove it")
        th.reynolds = t.fluid_density * t.slip_velocity * dm / t.fluid_viscosity
        th.prandtl = t.fluid_heat_capacity * t.fluid_viscosity / t.fluid_conductivity
        th.fluid_conductivity = t.fluid_conductivity
        alpha = nusselt(t.nusselt, th.reynolds, th.prandtl, 1.0 - d.volume_fraction) * t.fluid_conductivity / dm
    th.alpha = alpha     # with a correlation: at the mean volume fraction (the run uses the local one)
    th.top, th.bottom = t.top_temperature, t.bottom_temperature
    if (th.top is None) != (th.bottom is None):
        raise SceneError("thermal.top_temperature" if th.top is None else "thermal.bottom_temperature", None,
                         "give both top and bottom temperatures, or neither")
    if t.fluid_temperature is not None:
        th.fluid = t.fluid_temperature
    elif th.top is not None:
        th.fluid = 0.5 * (th.top + th.bottom)        # Tables 3.4 / 4.3
    elif t.initial_temperature is not None:
        th.fluid = t.initial_temperature
    else:
        raise SceneError("thermal.fluid_temperature", None, "required (or give top and bottom temperatures)")
    th.initial = t.initial_temperature if t.initial_temperature is not None else th.fluid
    th.initial_profile = t.initial_profile
    if t.initial_profile == "linear":
        if th.top is None:
            raise SceneError("thermal.initial_profile", "linear", "needs thermal.top_temperature and bottom_temperature")
        if t.initial_temperature is not None:
            raise SceneError("thermal.initial_temperature", t.initial_temperature,
                             "a linear initial_profile runs from bottom to top temperature; remove one of them")
    th.region = t.fixed_region_thickness
    if scene.box.boundary == "walls":
        if th.region:
            raise SceneError("thermal.fixed_region_thickness", th.region, "walls carry the temperatures; use 0")
    elif th.region:
        if th.top is None:
            raise SceneError("thermal.fixed_region_thickness", th.region, "needs thermal.top_temperature and bottom_temperature")
        if 2 * th.region >= d.box[1]:
            raise SceneError("thermal.fixed_region_thickness", th.region, f"must be below half the box height ({d.box[1] / 2:.4g} m)")
    th.shells = 1 if t.model == "lumped" else t.shells
    # time scales of the smallest particle (shortest): conduction, transfer, contact coupling
    R = d.min_diameter / 2
    rho_c = rho * cp
    th.t_conduction = rho_c * R * R / lam
    th.t_transfer = rho_c * R / (3 * alpha) if alpha > 0 else math.inf
    surface_cell = 1.0 - ((th.shells - 1) / th.shells) ** 3
    a_contact = 0.2 * R     # overlap circle of a 2 % overlap
    conductance = 6 * 2 * lam * math.sqrt(math.pi) * a_contact     # six such contacts
    th.coupling_limit = rho_c * 4 / 3 * math.pi * R ** 3 * surface_cell / conductance
    th.radiation_limit = math.inf
    # radiation is taken implicitly (stable at any step); for accuracy the default step
    # still resolves the radiative time of the surface shell, 4 sigma T^3 over its surface
    if scene.radiation.model != "none":
        t_max = max(v for v in (th.top, th.bottom, th.initial, th.fluid) if v is not None)
        g_rad = 4.0 * 5.670374419e-8 * t_max ** 3 * 4.0 * math.pi * R * R * scene.radiation.emissivity
        th.radiation_limit = rho_c * 4 / 3 * math.pi * R ** 3 * surface_cell / g_rad
    if t.coupling_interval is not None:
        th.interval = t.coupling_interval
    else:
        # resolve conduction, transfer and the contact coupling, and let the bed move
        # at most 1 % strain per thermal step (contacts then last several steps)
        t_motion = 0.01 / gamma if gamma > 0 else math.inf
        wanted = min(0.5 * th.coupling_limit, 0.5 * th.radiation_limit, 0.05 * th.t_transfer,
                     0.02 * th.t_conduction, t_motion)
        th.interval = max(1, int(wanted / d.dt))
    th.dt = th.interval * d.dt
    th.peclet = (dm / 2) ** 2 * gamma * rho * cp / lam
    th.biot = alpha * dm / lam
    return th
