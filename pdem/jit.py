"""One set of numba flags for every kernel of the project."""
from numba import njit

# cache: compile once per machine; error_model numpy: no zero-division branches in hot loops.
JIT = dict(cache=True, nogil=True, error_model="numpy")


def kernel(fn):
    return njit(**JIT)(fn)


def inline(fn):
    """Small scalar laws, inlined into the loops that call them."""
    return njit(inline="always", **JIT)(fn)
