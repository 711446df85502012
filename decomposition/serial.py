"""The one-rank stand-in with the interface of the slab domain: no ghosts (the
periodic images are found by the neighbour list), reductions are identities."""
import numpy as np

from pdem.models import Declared
from pdem.neighbours import Frame

from .key_order import PART_ROWS, key_parts


class SerialDomain:
    rank = 0
    size = 1
    is_root = True
    bytes_sent = 0
    n_ghosts = 0
    migrated = 0
    balance_interval = 0

    def __init__(self, box=None):
        self.frame = Frame.whole_box(box) if box is not None else None

    def attach(self, box):
        if self.frame is None:
            self.frame = Frame.whole_box(box)

    def declare(self):
        return Declared(scalars={"axis": -1, "bounds": np.zeros(2)}, accumulators={"migrated": 0.0})

    def restore(self, scalars, accumulators):
        pass

    def owns(self, x):
        return np.ones(len(x), dtype=bool)

    def start_range(self):
        return None          # one rank builds the whole start state

    def owned_part(self, state):
        return state

    def scatter_owned(self, state):
        return state

    def repeated_ids(self, ids):
        values, counts = np.unique(np.asarray(ids, dtype=np.int64), return_counts=True)
        return values[counts > 1]

    def sum(self, value):
        """Sum over ranks of a scalar or array (identity on one rank)."""
        return np.asarray(value, dtype=np.float64).copy() if np.ndim(value) else value

    def max(self, value):
        return [float(v) for v in value] if isinstance(value, (list, tuple, np.ndarray)) else value

    def gather_objects(self, value):
        return [value]

    def broadcast(self, value):
        return value

    def stream_to_root(self, arrays, consume, prepare=None):
        if prepare is not None:
            prepare(np.array([[0] * len(arrays), [len(a) for a in arrays]], dtype=np.int64),
                    [np.shape(a) for a in arrays])
        for k, array in enumerate(arrays):
            consume(k, 0, np.asarray(array))

    def stream_in_key_order(self, keys, arrays, consume, prepare=None, part_rows=PART_ROWS):
        """As SlabDomain.stream_in_key_order: the rows in key order, one part at a time."""
        keys = np.asarray(keys)
        if prepare is not None:
            prepare([np.shape(a) for a in arrays], [np.asarray(a).dtype for a in arrays])
        if not len(keys):
            return
        order, _, bounds = key_parts(keys, keys.min(), keys.max(), len(keys), part_rows)
        for first, end in zip(bounds[:-1], bounds[1:]):
            if end > first:
                rows = order[first:end]
                consume(int(first), [np.asarray(a)[rows] for a in arrays])

    def imbalance(self, n_owned):
        return 1.0

    def gather(self, arrays):
        return arrays

    def balance(self, state, cost):
        pass

    def migrate(self, state, fields, pair_tables):
        state.drop_ghosts()
        return state, fields, pair_tables

    def order_for_ghosts(self, x, n, order):
        return order

    def exchange_ghosts(self, state):
        pass

    def update_ghosts(self, state, deep=False):
        pass

    def begin_ghost_update(self, state):
        pass

    def finish_ghost_update(self, state):
        pass

    def update_ghost_values(self, values):
        pass

    def exchange_pair_values(self, owned, ghosts, values, ids):
        return values.copy()      # no ghosts on one rank

    def abort(self, code=1):
        raise SystemExit(code)

    def close(self):
        pass
