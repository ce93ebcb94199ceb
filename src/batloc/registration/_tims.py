"""Translation- and rotation-invariant measurements (TIMs) and the pairwise-consistency graph.

For correspondences ``(a_i, b_i)`` with ``b_i = s R a_i + t + e_i``, ``|e_i| <= noise_bound``,
the TIM of a pair is ``(a_j - a_i, b_j - b_i)``: it no longer depends on ``t``, and its lengths
no longer depend on ``R`` (Yang, Shi & Carlone 2020, Sec. IV). Two correspondences are
*consistent* when their TIM lengths agree within ``2 noise_bound`` (known scale), or when the
pair's scale ratio agrees with the estimated scale within its bound (scale estimation).

Private module: the graph is a dense bitset (``uint64`` rows of ``ceil(N/64)`` words, so
N = 5000 takes 3.1 MB) that :mod:`._maxclique` consumes directly.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ._bits import n_words


@njit(cache=True)
def _graph_known_scale(src, dst, scale, thr, use_axis, axis_src, axis_dst, axis_slack, adj):
    n = src.shape[0]
    one = np.uint64(1)
    for i in range(n):
        ax, ay, az = src[i, 0], src[i, 1], src[i, 2]
        bx, by, bz = dst[i, 0], dst[i, 1], dst[i, 2]
        wi = i >> 6
        bi = one << np.uint64(i & 63)
        for j in range(i + 1, n):
            dax = src[j, 0] - ax
            day = src[j, 1] - ay
            daz = src[j, 2] - az
            dbx = dst[j, 0] - bx
            dby = dst[j, 1] - by
            dbz = dst[j, 2] - bz
            la = np.sqrt(dax * dax + day * day + daz * daz)
            lb = np.sqrt(dbx * dbx + dby * dby + dbz * dbz)
            if abs(lb - scale * la) > thr:
                continue
            if use_axis:
                pa = dax * axis_src[0] + day * axis_src[1] + daz * axis_src[2]
                pb = dbx * axis_dst[0] + dby * axis_dst[1] + dbz * axis_dst[2]
                if abs(pb - scale * pa) > thr + scale * la * axis_slack:
                    continue
            adj[i, j >> 6] |= one << np.uint64(j & 63)
            adj[j, wi] |= bi


@njit(cache=True)
def _pair_scales(src, dst, thr):
    """Scale TIMs ``s_ij = |b_ij| / |a_ij|`` and bounds ``thr / |a_ij|`` for all pairs i < j
    whose source length is non-zero; returns (values, bounds, i, j)."""
    n = src.shape[0]
    m = n * (n - 1) // 2
    vals = np.empty(m)
    bnds = np.empty(m)
    ii = np.empty(m, dtype=np.int32)
    jj = np.empty(m, dtype=np.int32)
    k = 0
    for i in range(n):
        for j in range(i + 1, n):
            la = 0.0
            lb = 0.0
            for d in range(3):
                x = src[j, d] - src[i, d]
                y = dst[j, d] - dst[i, d]
                la += x * x
                lb += y * y
            la = np.sqrt(la)
            if la <= 1e-12:
                continue
            vals[k] = np.sqrt(lb) / la
            bnds[k] = thr / la
            ii[k] = i
            jj[k] = j
            k += 1
    return vals[:k], bnds[:k], ii[:k], jj[:k]


@njit(cache=True)
def _graph_from_pairs(ii, jj, keep, adj):
    one = np.uint64(1)
    for k in range(ii.shape[0]):
        if keep[k]:
            i = ii[k]
            j = jj[k]
            adj[i, j >> 6] |= one << np.uint64(j & 63)
            adj[j, i >> 6] |= one << np.uint64(i & 63)


def consistency_graph(src: np.ndarray, dst: np.ndarray, thr: float, scale: float = 1.0,
                      axis: tuple[np.ndarray, np.ndarray, float] | None = None) -> np.ndarray:
    """Pairwise-consistency graph with a known scale.

    Parameters
    ----------
    src, dst : ndarray, shape (N, 3)
        Correspondences (row i of ``src`` matches row i of ``dst``), same units as ``thr``.
    thr : float
        Bound on ``| |b_ij| - s |a_ij| |`` (``2 noise_bound sqrt(cbar2)``).
    scale : float
        Known scale ``s``.
    axis : (axis_src (3,), axis_dst (3,), slack) or None
        Optional rotation prior ``R axis_src ~ axis_dst`` within an angle ``theta``:
        a pair is also required to satisfy ``| b_ij . axis_dst - s a_ij . axis_src | <=
        thr + s |a_ij| slack`` with ``slack = 2 sin(theta / 2)``.

    Returns
    -------
    adj : ndarray of uint64, shape (N, ceil(N / 64))
        Symmetric adjacency bitset without self-loops.
    """
    src = np.ascontiguousarray(src, dtype=np.float64)
    dst = np.ascontiguousarray(dst, dtype=np.float64)
    n = len(src)
    adj = np.zeros((n, n_words(n)), dtype=np.uint64)
    if axis is None:
        a_s = a_d = np.zeros(3)
        use, slack = False, 0.0
    else:
        a_s = np.asarray(axis[0], dtype=np.float64)
        a_d = np.asarray(axis[1], dtype=np.float64)
        use, slack = True, float(axis[2])
    _graph_known_scale(src, dst, float(scale), float(thr), use, a_s, a_d, slack, adj)
    return adj


def pair_scales(src: np.ndarray, dst: np.ndarray, thr: float):
    """All pairwise scale TIMs: (values (M,), bounds (M,), i (M,), j (M,)), M <= N(N-1)/2."""
    return _pair_scales(np.ascontiguousarray(src, dtype=np.float64),
                        np.ascontiguousarray(dst, dtype=np.float64), float(thr))


def graph_from_pairs(n: int, ii: np.ndarray, jj: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Adjacency bitset (N, ceil(N/64)) with an edge for every pair ``k`` where ``keep[k]``."""
    adj = np.zeros((n, n_words(n)), dtype=np.uint64)
    _graph_from_pairs(ii, jj, np.asarray(keep, dtype=np.bool_), adj)
    return adj
