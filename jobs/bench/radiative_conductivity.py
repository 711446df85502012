#!/usr/bin/env python
"""What the radiation cutoff costs in accuracy: the radiative conductivity of static
black beds, printed as one JSON object.

For a bed whose temperature varies slowly and linearly in y, the pair exchange
Q_ij = sigma AF_ij (T_j^4 - T_i^4) ~ 4 sigma T^3 AF_ij (T_j - T_i) gives the flux of
(5.47) q_y = -k dT/dy with
    k / (4 sigma T^3 d) = sum_pairs AF_ij dy_ij^2 / (V d),
so the view factors alone fix it. Random periodic beds of 12^3 diameters at
phi = 0.40, 0.50, 0.60, cutoffs 2, 3, 5, 7 d, with the share of the emission that
no neighbour within the cutoff receives. For orientation, the Breitbach-Barthels
correlation for black spheres of high conductivity,
(1 - sqrt(1 - psi)) psi + sqrt(1 - psi) (B + 1)/B, B = 1.25 ((1 - psi)/psi)^(10/9),
psi = 1 - phi, is printed beside (a continuum correlation, not a reference the
model must meet).

    python jobs/bench/radiative_conductivity.py
"""
import json
import sys

import numpy as np


def main():
    from pdem.box import Box
    from pdem.scene import load_scene
    from pdem.simulation import initial_state
    from radiation import view_factors
    rows = []
    for phi in (0.40, 0.50, 0.60):
        scene = load_scene(text=f'[particles]\nvolume_fraction = {phi}\ndiameter = 1.0\ndensity = 1.0\nseed = 2\n'
                                '[box]\nboundary = "periodic"\nsize_in_diameters = [12, 12, 12]\n'
                                '[contact]\nstiffness = 1e4\n')
        state = initial_state(scene, Box(scene.derived.box, "periodic"))
        L = np.array(scene.derived.box)
        area = 4.0 * np.pi * state.radius ** 2
        psi = 1.0 - phi
        b = 1.25 * ((1.0 - psi) / psi) ** (10.0 / 9.0)
        correlation = (1.0 - np.sqrt(1.0 - psi)) * psi + np.sqrt(1.0 - psi) * (b + 1.0) / b
        for cutoff in (2.0, 3.0, 5.0, 7.0):
            F = view_factors(state.x, state.radius, box=L, cutoff=cutoff).tocoo()
            af = area[F.row] * F.data                       # each unordered pair appears twice
            dy = state.x[F.col, 1] - state.x[F.row, 1]
            dy -= L[1] * np.rint(dy / L[1])
            conductivity = 0.5 * np.sum(af * dy ** 2) / np.prod(L)
            escaping = 1.0 - af.sum() / area.sum()
            rows.append({"phi": phi, "cutoff_in_diameters": cutoff, "conductivity_over_4_sigma_T3_d": conductivity,
                         "escaping": escaping, "breitbach_barthels": correlation})
    json.dump({"beds": "random periodic, 12^3 d, eps = 1", "rows": rows}, sys.stdout, indent=2)
    print()


if __name__ == "__main__":
    main()
