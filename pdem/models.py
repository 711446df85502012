"""The one small interface through which the step loop composes its models.

A model (contact springs, walls, thermal, radiation, and any later one) declares
what it owns in a `Declared`: per-particle fields of the owned particles (its
`ghost_fields` say which of them ghosts need), tables keyed by id pair, scalars alike on every rank, and
accumulators that are sums over ranks. Migration, checkpoints and restart iterate
over these declarations and nothing else (cf. LAMMPS' granular sub-model slots:
each slot declares its history and parameters; HOOMD-blue's evaluator/driver split:
the loop is written once, the model only says what it computes).

Hooks, all optional; every one is timed under the model's `phase`:
    forces(sim, with_stress)   inside the force pass, after the neighbour list
    after_step(sim)            at the end of every DEM step (a model keeps its own interval)
    sample(sim) -> dict        its series columns (collective: reduces over ranks)
    snapshot_fields(sim)       its per-particle snapshot columns (owned rows)
"""
import time
from dataclasses import dataclass, field


@dataclass
class Declared:
    fields: dict = field(default_factory=dict)        # name -> owned rows, (n_owned, ...)
    pairs: dict = field(default_factory=dict)         # name -> (unordered pair keys int64, values (m, ...))
    scalars: dict = field(default_factory=dict)       # name -> value, the same on every rank
    accumulators: dict = field(default_factory=dict)  # name -> float or array: this rank's share of a sum


class Model:
    name = "model"          # key of its declarations in checkpoints
    phase = "model"         # where its time is booked
    ghost_fields = ()       # declared fields that ghosts need too (refreshed after every layout change)

    def declare(self, sim):
        """What this model owns now (views, no copies)."""
        return Declared()

    def adopt(self, sim, fields, pairs):
        """The layout changed (migration, sorting, a restart): `fields` are this model's
        owned rows in the new order, ghosts of `ghost_fields` appended (len(state) rows);
        `pairs` its tables as carried. Called after the neighbour list is built."""

    def restore(self, scalars, accumulators):
        """Scalars and this rank's accumulators from a checkpoint, before `adopt`."""

    def forces(self, sim, with_stress):
        pass

    def after_step(self, sim):
        """Once per step, after its force pass (sim.step_count and sim.time already
        count the step), before the closing half-kick of the velocities."""

    def sample(self, sim):
        return {}

    def snapshot_fields(self, sim):
        return {}


class Timers(dict):
    """Seconds per phase; a phase timed inside another is booked to itself only."""

    def __init__(self, phases):
        super().__init__(dict.fromkeys(phases, 0.0))
        self._inner = []

    def phase(self, name):
        """A context timing `name` (a class, not a generator: the step times a phase
        every step, and contextlib's machinery took a few microseconds of it)."""
        return _Phase(self, name)


class _Phase:
    __slots__ = ("timers", "name", "t0")

    def __init__(self, timers, name):
        self.timers, self.name = timers, name

    def __enter__(self):
        self.timers._inner.append(0.0)
        self.t0 = time.perf_counter()

    def __exit__(self, *exception):
        elapsed = time.perf_counter() - self.t0
        timers = self.timers
        inner = timers._inner.pop()
        timers[self.name] = timers.get(self.name, 0.0) + elapsed - inner
        if timers._inner:
            timers._inner[-1] += elapsed
        return False
