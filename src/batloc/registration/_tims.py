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

from ._bits import lowest_bit_index, n_words


@njit(cache=True)
def all_finite(src, dst):
    """True when every entry of the two float arrays is finite (one pass, no temporaries)."""
    for x in src.flat:
        if not np.isfinite(x):
            return False
    for x in dst.flat:
        if not np.isfinite(x):
            return False
    return True


@njit(cache=True)
def _graph_known_scale(src, dst, scale, thr, use_axis, axis_src, axis_dst, axis_slack, adj):
    """Fill ``adj`` (zeros on entry) with the consistent pairs.

    Row ``i`` is tested against ``j > i`` in runs of whole bytes (from the byte holding ``i + 1``
    to the last one, the coordinates zero-padded past ``N``): a loop without branches over
    coordinate columns, which the compiler vectorises (SIMD square roots); each byte of results
    is then packed, its bits outside ``(i, N)`` cleared, and mirrored into the rows ``j``. The
    tests are those of the scalar form, value for value (an edge unless a bound is exceeded).
    """
    n = src.shape[0]
    ng = (n + 7) >> 3  # bytes of a row
    m = 8 * ng
    sx = np.zeros(m)
    sy = np.zeros(m)
    sz = np.zeros(m)
    dx = np.zeros(m)
    dy = np.zeros(m)
    dz = np.zeros(m)
    for i in range(n):
        sx[i] = src[i, 0]
        sy[i] = src[i, 1]
        sz[i] = src[i, 2]
        dx[i] = dst[i, 0]
        dy[i] = dst[i, 1]
        dz[i] = dst[i, 2]
    near = np.zeros(m, dtype=np.uint8)  # 1: pair (i, j) consistent
    a0, a1, a2 = axis_src[0], axis_src[1], axis_src[2]
    b0, b1, b2 = axis_dst[0], axis_dst[1], axis_dst[2]
    one = np.uint64(1)
    for i in range(n):
        ax, ay, az = sx[i], sy[i], sz[i]
        bx, by, bz = dx[i], dy[i], dz[i]
        g0 = (i + 1) >> 3
        if use_axis:
            for j in range(8 * g0, m):
                dax = sx[j] - ax
                day = sy[j] - ay
                daz = sz[j] - az
                dbx = dx[j] - bx
                dby = dy[j] - by
                dbz = dz[j] - bz
                la = np.sqrt(dax * dax + day * day + daz * daz)
                lb = np.sqrt(dbx * dbx + dby * dby + dbz * dbz)
                pa = dax * a0 + day * a1 + daz * a2
                pb = dbx * b0 + dby * b1 + dbz * b2
                near[j] = np.uint8(not ((abs(lb - scale * la) > thr)
                                        | (abs(pb - scale * pa) > thr + scale * la * axis_slack)))
        else:
            for j in range(8 * g0, m):
                dax = sx[j] - ax
                day = sy[j] - ay
                daz = sz[j] - az
                dbx = dx[j] - bx
                dby = dy[j] - by
                dbz = dz[j] - bz
                la = np.sqrt(dax * dax + day * day + daz * daz)
                lb = np.sqrt(dbx * dbx + dby * dby + dbz * dbz)
                near[j] = np.uint8(not (abs(lb - scale * la) > thr))
        wi = i >> 6
        bi = one << np.uint64(i & 63)
        for g in range(g0, ng):
            e = 8 * g
            byte = np.uint64(near[e] | (near[e + 1] << 1) | (near[e + 2] << 2) | (near[e + 3] << 3)
                             | (near[e + 4] << 4) | (near[e + 5] << 5) | (near[e + 6] << 6)
                             | (near[e + 7] << 7))
            if g == g0:
                byte &= np.uint64(0xFF) << np.uint64((i + 1) & 7)
            if g == ng - 1 and (n & 7) != 0:
                byte &= (one << np.uint64(n & 7)) - one
            if byte == 0:
                continue
            adj[i, g >> 3] |= byte << np.uint64(8 * (g & 7))
            while byte != 0:
                adj[e + lowest_bit_index(byte), wi] |= bi
                byte &= byte - one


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
