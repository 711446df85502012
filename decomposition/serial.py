"""The one-rank stand-in with the interface the MPI domain will have."""
import numpy as np


class SerialDomain:
    rank = 0
    size = 1
    is_root = True

    def sum(self, value):
        """Sum over ranks of a scalar or array (identity on one rank)."""
        return np.asarray(value, dtype=np.float64).copy() if np.ndim(value) else value

    def max(self, value):
        return value

    def abort(self, code=1):
        raise SystemExit(code)
