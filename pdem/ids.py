"""Particle ids and the one key for id pairs (contacts, radiation, decomposition).

Ids are non-negative and below ID_LIMIT = 2**31 (enforced when a start state is
loaded); two of them pack into one int64 key, first id in the high bits, so keys
sort by (first, second) and unpack exactly.
"""
import numpy as np

from .jit import kernel

ID_BITS = 31
ID_LIMIT = 2 ** ID_BITS
_LOW = np.int64(ID_LIMIT - 1)


def pair_key(a, b):
    """Key of the ordered pair (a, b)."""
    return (np.asarray(a, dtype=np.int64) << ID_BITS) | np.asarray(b, dtype=np.int64)


def unordered_pair_key(a, b):
    """Key of the unordered pair {a, b}: (smaller id, larger id)."""
    a, b = np.asarray(a, dtype=np.int64), np.asarray(b, dtype=np.int64)
    return pair_key(np.minimum(a, b), np.maximum(a, b))


@kernel
def unordered_pair_keys_of(ids, rows, cols):
    """unordered_pair_key(ids[rows], ids[cols]) in one pass (the numpy expression made
    five temporaries of the pairs' length: 0.56 s on 13 million pairs)."""
    keys = np.empty(rows.shape[0], dtype=np.int64)
    for k in range(rows.shape[0]):
        a, b = np.int64(ids[rows[k]]), np.int64(ids[cols[k]])
        keys[k] = (min(a, b) << ID_BITS) | max(a, b)
    return keys


def split_pair_key(keys):
    """(first ids, second ids) of keys."""
    keys = np.asarray(keys, dtype=np.int64)
    return keys >> ID_BITS, keys & _LOW
