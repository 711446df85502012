"""One set of numba flags for every kernel of the project."""
from numba import njit

# cache: compile once per machine; error_model numpy: no zero-division branches in hot loops.
# fastmath without reassociation: x/L becomes x*(1/L) hoisted out of loops (arcp) and
# multiply-adds fuse (contract); sums keep their order, so results stay reproducible.
JIT = dict(cache=True, nogil=True, error_model="numpy",
           fastmath={"nnan", "ninf", "nsz", "arcp", "contract"})


def kernel(fn):
    return njit(**JIT)(fn)


def inline(fn):
    """Small scalar laws, inlined into the loops that call them."""
    return njit(inline="always", **JIT)(fn)
