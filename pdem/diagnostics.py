"""Domain-averaged diagnostics. Sums are local; `domain.sum` reduces them over ranks."""
import math

import numpy as np

from .box import minimum_image
from .jit import kernel


@kernel
def elastic_energy(x, radius, nbr_start, nbr_j, hist, box, periodic, offset, k_n, k_t,
                   wall_hist, height, walls, n_owned):
    """Energy stored in normal and tangential springs (pairs and walls); a pair with
    a ghost counts half here (its other half is on the ghost's own rank)."""
    n = nbr_start.shape[0] - 1
    energy = 0.0
    for i in range(n):
        for k in range(nbr_start[i], nbr_start[i + 1]):
            j = nbr_j[k]
            dx, dy, dz, _, _, _ = minimum_image(x[i, 0] - x[j, 0], x[i, 1] - x[j, 1], x[i, 2] - x[j, 2],
                                                box, periodic, offset)
            delta = radius[i] + radius[j] - math.sqrt(dx * dx + dy * dy + dz * dz)
            if delta > 0.0:
                weight = 0.5 if j < n_owned else 0.25
                energy += weight * k_n * delta * delta
                energy += weight * k_t * (hist[k, 0] ** 2 + hist[k, 1] ** 2 + hist[k, 2] ** 2)
    if walls:
        for i in range(n_owned):
            for w in range(2):
                gap = x[i, 1] if w == 0 else height - x[i, 1]
                delta = radius[i] - gap
                if delta > 0.0:
                    energy += 0.5 * k_n * delta * delta
                    energy += 0.5 * k_t * (wall_hist[i, w, 0] ** 2 + wall_hist[i, w, 1] ** 2
                                           + wall_hist[i, w, 2] ** 2)
    return energy


def velocity_profile_sums(y, v, mass, height, bins):
    """Per y bin: particle count, mass and mass-weighted velocity sums (local)."""
    index = np.clip((y / height * bins).astype(np.int64), 0, bins - 1)
    count = np.bincount(index, minlength=bins).astype(np.float64)
    mass_sum = np.bincount(index, weights=mass, minlength=bins)
    momentum = np.stack([np.bincount(index, weights=mass * v[:, c], minlength=bins) for c in range(3)], axis=1)
    return index, count, mass_sum, momentum


def sample(sim):
    """One row of every series, reduced over the domain."""
    st, box, domain = sim.state, sim.box, sim.domain
    n = st.n_owned
    x, v, omega, m = st.x[:n], st.v[:n], st.omega[:n], st.mass[:n]
    bins = sim.scene.output.profile_bins
    index, count, mass_sum, momentum = velocity_profile_sums(x[:, 1], v, m, box.lengths[1], bins)
    count = domain.sum(count)
    mass_sum = domain.sum(mass_sum)
    momentum = domain.sum(momentum)
    mean_v = momentum / np.maximum(mass_sum, 1e-300)[:, None]
    fluct = v - mean_v[index]
    kinetic_stress = np.einsum("i,ia,ib->ab", m, fluct, fluct)
    local = np.array([
        0.5 * np.sum(m[:, None] * fluct ** 2),
        0.5 * np.sum(m[:, None] * v ** 2),
        0.5 * np.sum(st.inertia[:n, None] * omega ** 2),
    ])
    ke_fluct, ke_trans, ke_rot = domain.sum(local)
    walls = sim.wall_model
    wall_hist = walls.hist if walls is not None else np.zeros((1, 2, 3))
    e_el = domain.sum(elastic_energy(st.x, st.radius, sim.nlist.start, sim.nlist.partners, sim.contacts.hist,
                                     box.lengths, sim.nlist.frame.periodic, box.offset, sim.k_n, sim.k_t,
                                     wall_hist, box.lengths[1], sim.walls, n))
    volume = box.volume
    stress = domain.sum(sim.contacts.stress) / volume
    n_pp = domain.sum(float(sim.contacts.n_contacts))
    n_pw = domain.sum(float(walls.n_contacts if walls is not None else 0))
    n_total = domain.sum(float(n))
    row = {
        "step": sim.step_count,
        "time": sim.time,
        "strain": sim.time * box.shear_rate if box.boundary == "lees_edwards" else sim.time * 2 * box.wall_velocity / box.lengths[1],
        "kinetic_energy": ke_fluct,
        "kinetic_energy_translational": ke_trans,
        "kinetic_energy_rotational": ke_rot,
        "elastic_energy": e_el,
        "momentum": domain.sum(np.sum(m[:, None] * v, axis=0)),
        "stress": stress,
        "stress_kinetic": domain.sum(kinetic_stress) / volume,
        "pressure": float(np.trace(stress) / 3.0),
        "n_contacts": n_pp,
        "coordination": (2.0 * n_pp + n_pw) / max(n_total, 1.0),
        "velocity_profile": mean_v[:, 0],
        "neighbour_builds": sim.nlist.builds,
        # the decomposition's own series (not part of the physics: they differ with the rank count)
        "decomposition_imbalance": domain.imbalance(n),
        "decomposition_migrations": domain.sum(float(domain.migrated)),
        "decomposition_ghosts": domain.sum(float(domain.n_ghosts)),
    }
    for model in sim.models:
        row.update(model.sample(sim))
    if walls is not None:
        row["n_wall_contacts"] = n_pw
        row["wall_force"] = domain.sum(walls.force)
        area = box.lengths[0] * box.lengths[2]
        # shear stress on the top wall: x force the particles exert on it per area
        row["wall_shear_stress"] = float(row["wall_force"][1, 0] / area)
    return row
