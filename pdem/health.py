"""The health guard: non-finite positions, velocities, forces or temperatures,
or an overlap beyond `integration.max_overlap` of the smaller diameter, stop the run
on every rank with one line naming the step, the particle ids and the knob to turn.

It costs nothing measurable: the integrator returns the sum of the squared
displacements besides their largest (non-finite when anything is), the force pass
the largest overlap, and all of it
travels in the one small reduction that every step makes for the rebuild check,
together with the checkpoint and stop requests."""
import math

import numpy as np

from .box import image_shifts
from .errors import RunError

MEASURE, OVERLAP, TEMPERATURE, CHECKPOINT, STOP, NEAR = range(6)


class Health:
    def __init__(self, scene):
        self.max_overlap = scene.integration.max_overlap
        self.temperature_broken = False

    def flag_temperature(self):
        self.temperature_broken = True

    def reduce(self, sim, measure, requests=(0.0, 0.0), near_measure=math.inf):
        """The step's one reduction: [rebuild measure (inf if not finite), largest overlap,
        broken temperatures, checkpoint wanted, stop wanted, the contacts' near-list
        measure (Simulation.near_mode_of_step)], each the max over ranks."""
        walls = sim.wall_model
        overlap = sim.contacts.worst_overlap if walls is None else max(sim.contacts.worst_overlap,
                                                                        walls.worst_overlap)
        return sim.domain.max([measure if measure == measure else math.inf, overlap,
                               float(self.temperature_broken), *requests,
                               near_measure if near_measure == near_measure else math.inf])

    def broken(self, reduced):
        return (not math.isfinite(reduced[MEASURE]) or reduced[OVERLAP] > self.max_overlap
                or reduced[TEMPERATURE] > 0.0)

    def fail(self, sim, reduced):
        """Every rank finds its offending particles; the root writes one line; every
        rank raises it (collective: nothing waits, the partial results are kept)."""
        st, n = sim.state, sim.state.n_owned
        step = sim.step_count + 1
        found = []
        for name, values in (("position", st.x[:n]), ("velocity", st.v[:n]), ("spin", st.omega[:n]),
                             ("force", sim.force[:n])):
            bad = ~np.all(np.isfinite(values), axis=1)
            if bad.any():
                found.append((name, st.ids[:n][bad].tolist()))
        if sim.thermal is not None:
            bad = ~np.all(np.isfinite(sim.thermal.T[:n]), axis=1)
            if bad.any():
                found.append(("temperature", st.ids[:n][bad].tolist()))
        overlaps = []
        if reduced[OVERLAP] > self.max_overlap:
            overlaps = _overlapping(sim, self.max_overlap)
        everything = sim.domain.gather_objects((found, overlaps))
        message = None
        if everything is not None:
            kinds = {}
            for part, _ in everything:
                for name, ids in part:
                    kinds.setdefault(name, []).extend(ids)
            pairs = sorted({p for _, ov in everything for p in ov}, key=lambda p: -p[2])
            if kinds:
                what = "; ".join(f"non-finite {name} of particle{'s' if len(ids) > 1 else ''} "
                                 f"{_some(sorted(ids))}" for name, ids in kinds.items())
                message = (f"stopped at step {step}: {what}; lower integration.time_step (now {sim.dt:.3g} s) "
                           f"or raise integration.steps_per_contact")
            elif pairs:
                a, b, worst = pairs[0]
                more = f" and {len(pairs) - 1} more pair(s)" if len(pairs) > 1 else ""
                message = (f"stopped at step {step}: particles {a} and {b} overlap by {worst:.3g} of the smaller "
                           f"diameter{more}, above integration.max_overlap = {self.max_overlap:g}; "
                           "raise contact.stiffness (lower shear.gdot_star) or lower the volume fraction")
            else:
                message = (f"stopped at step {step}: the health guard saw a broken state (overlap "
                           f"{reduced[OVERLAP]:.3g}); lower integration.time_step")
        message = sim.domain.broadcast(message)
        raise RunError(message, collective=True)


def _some(ids, shown=5):
    head = ", ".join(str(i) for i in ids[:shown])
    return head + (f" (+{len(ids) - shown} more)" if len(ids) > shown else "")


def _overlapping(sim, limit):
    """(id, id, overlap / smaller diameter) of the owned rows' pairs beyond `limit`,
    and of the wall contacts (id, 'wall')."""
    st, nl = sim.state, sim.nlist
    n = st.n_owned
    found = []
    count = int(nl.start[n]) if n else 0
    if count:
        rows = np.repeat(np.arange(n), np.diff(nl.start[:n + 1]))
        cols = nl.partners[:count]
        shifts = np.empty((27, 3))
        image_shifts(sim.box.lengths, sim.pair_offset, shifts)
        d = st.x[rows] - st.x[cols] - shifts[nl.images[:count].astype(np.int64)]
        r = np.sqrt(np.sum(d * d, axis=1))
        fraction = (st.radius[rows] + st.radius[cols] - r) / (2.0 * np.minimum(st.radius[rows], st.radius[cols]))
        for k in np.nonzero(fraction > limit)[0]:
            a, b = int(st.ids[rows[k]]), int(st.ids[cols[k]])
            found.append((min(a, b), max(a, b), float(fraction[k])))
    if sim.walls:
        height = sim.box.lengths[1]
        for w, gap in enumerate((st.x[:n, 1], height - st.x[:n, 1])):
            fraction = (st.radius[:n] - gap) / (2.0 * st.radius[:n])
            for k in np.nonzero(fraction > limit)[0]:
                found.append((int(st.ids[k]), "bottom wall" if w == 0 else "top wall", float(fraction[k])))
    return found
