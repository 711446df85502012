"""Wall-bounded shear cell: walls hold, and their traction balances the bulk shear stress."""
import numpy as np

from conftest import simulation

D = 1e-3


def test_walls_contain_particles_and_balance_bulk_shear_stress():
    tables = {"particles": {"diameter": D, "density": 2500.0, "seed": 2, "volume_fraction": 0.55},
              "box": {"boundary": "walls", "size_in_diameters": [8, 8, 8]},
              "shear": {"rate": 10.0, "gdot_star": 0.01},
              "contact": {"restitution": 0.9, "friction": 0.5}}
    sim = simulation(tables)
    H = sim.box.lengths[1]
    steps_per_strain = int(1.0 / (10.0 * sim.dt))
    sim.run(steps_per_strain)                      # start-up
    bulk, wall, bottom, top = [], [], [], []
    lowest, highest = H, 0.0
    for _ in range(200):                           # two more units of strain
        sim.run(steps_per_strain // 100)
        row = sim.sample()
        # momentum balance: (contact + kinetic) stress_yx equals the traction on the top wall
        bulk.append(row["stress"][1, 0] + row["stress_kinetic"][1, 0])
        wall.append(row["wall_shear_stress"])
        bottom.append(row["wall_force"][0, 0])
        top.append(row["wall_force"][1, 0])
        lowest = min(lowest, float(np.min(sim.state.x[:, 1] - sim.state.radius)))
        highest = max(highest, float(np.max(sim.state.x[:, 1] + sim.state.radius)))
    # no particle passes a wall (overlaps stay a small fraction of a diameter)
    assert lowest > -0.05 * D and highest < H + 0.05 * D
    assert sim.box.wall_velocity > 0

    def mean_and_error(series):
        blocks = np.array(series).reshape(20, -1).mean(axis=1)   # 20 blocks of 0.1 strain
        return blocks.mean(), blocks.std(ddof=1) / np.sqrt(len(blocks))
    b, eb = mean_and_error(bulk)
    w, ew = mean_and_error(wall)
    assert b < 0 and w < 0        # the top wall is dragged backwards (compressive-positive sign)
    assert abs(b - w) < 3 * np.hypot(eb, ew) + 0.02 * abs(w)
    assert abs(b - w) < 0.15 * abs(w)
    # the walls pull in opposite directions with equal mean force
    tb, etb = mean_and_error(bottom)
    tt, ett = mean_and_error(top)
    assert abs(tb + tt) < 3 * np.hypot(etb, ett) + 0.02 * abs(tt)
