"""Bitset helpers for the compiled graph kernels (rows of ``uint64`` words, bit ``v`` = vertex ``v``).

Private: used by :mod:`._tims` (graph construction) and :mod:`._maxclique` (cores, cliques).
"""
from __future__ import annotations

import numpy as np
from numba import njit

_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)
_DEBRUIJN = np.uint64(0x03F79D71B4CB0A89)
_DEBRUIJN_TABLE = np.zeros(64, dtype=np.int64)
for _i in range(64):
    _DEBRUIJN_TABLE[(((1 << _i) * 0x03F79D71B4CB0A89) & 0xFFFFFFFFFFFFFFFF) >> 58] = _i
del _i


def n_words(n: int) -> int:
    """Number of 64-bit words for a bitset over ``n`` vertices."""
    return max(1, (int(n) + 63) // 64)


@njit(cache=True, inline="always")
def popcount64(x):
    x = x - ((x >> np.uint64(1)) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return np.int64((x * _H01) >> np.uint64(56))


@njit(cache=True, inline="always")
def lowest_bit_index(x):
    """Index of the lowest set bit of a non-zero uint64."""
    low = x & (~x + np.uint64(1))
    return _DEBRUIJN_TABLE[np.int64((low * _DEBRUIJN) >> np.uint64(58))]


@njit(cache=True)
def popcount_row(row):
    c = 0
    for w in range(row.shape[0]):
        if row[w] != 0:
            c += popcount64(row[w])
    return c


@njit(cache=True)
def row_members(row, out):
    """Write the set bits of ``row`` into ``out`` (ascending); return how many."""
    k = 0
    for w in range(row.shape[0]):
        x = row[w]
        while x != 0:
            b = lowest_bit_index(x)
            out[k] = w * 64 + b
            k += 1
            x &= x - np.uint64(1)
    return k
