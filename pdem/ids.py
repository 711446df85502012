"""Particle ids and the one key for id pairs (contacts, radiation, decomposition).

Ids are non-negative and below ID_LIMIT = 2**31 (enforced when a start state is
loaded); two of them pack into one int64 key, first id in the high bits, so keys
sort by (first, second) and unpack exactly.
"""
import numpy as np

from .jit import inline, kernel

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


def has_end_among(lo, hi, sorted_ids):
    """Which pairs (ids lo, hi: split_pair_key) have an end among the ascending ids, by
    binary search (np.isin sorts the ids again at every call)."""
    if not len(sorted_ids):
        return np.zeros(len(lo), dtype=bool)
    last = len(sorted_ids) - 1
    return ((sorted_ids[np.minimum(np.searchsorted(sorted_ids, lo), last)] == lo)
            | (sorted_ids[np.minimum(np.searchsorted(sorted_ids, hi), last)] == hi))


@kernel
def id_buckets(sorted_ids):
    """(lowest, shift, starts) for id_range over ascending ids: bucket b holds the ids in
    [lowest + b << shift, lowest + (b + 1) << shift), from sorted_ids[starts[b]] on, with
    at most as many buckets as ids (about one id each, whatever the ids' spread; a
    rank's ids are any subset of the run's: O(n) memory, not O(largest id))."""
    n = sorted_ids.shape[0]
    if n == 0:
        return np.int64(0), np.int64(0), np.zeros(1, dtype=np.int64)
    lowest = np.int64(sorted_ids[0])
    span = np.int64(sorted_ids[n - 1]) - lowest + 1
    shift = np.int64(0)
    while (span >> shift) > n:
        shift += 1
    count = (span >> shift) + 1
    starts = np.empty(count + 1, dtype=np.int64)
    k = 0
    for b in range(count + 1):
        edge = lowest + (np.int64(b) << shift)
        while k < n and sorted_ids[k] < edge:
            k += 1
        starts[b] = k
    return lowest, shift, starts


@inline
def id_range(v, sorted_ids, lowest, shift, starts):
    """(searchsorted(sorted_ids, v), searchsorted(sorted_ids, v + 1)): where id v lies in
    the ascending ids (an empty range if it is not there), from id_buckets' buckets in
    about one step (binary searches took ~18 scattered reads each at 230,000 ids)."""
    if v < lowest:
        return 0, 0
    b = (v - lowest) >> shift
    if b >= starts.shape[0] - 1:
        return sorted_ids.shape[0], sorted_ids.shape[0]
    c, end = starts[b], starts[b + 1]
    while c < end and sorted_ids[c] < v:
        c += 1
    first = c
    while c < end and sorted_ids[c] == v:
        c += 1
    return first, c
