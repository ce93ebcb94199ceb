"""Adaptive voting: exact truncated-least-squares estimation of a scalar (TEASER, Sec. V-A, Thm. 6).

Each measurement ``v_i`` with bound ``c_i`` votes for the interval ``[v_i - c_i, v_i + c_i]``.
The TLS cost ``sum_i min((x - v_i)^2 / c_i^2, cbar2)`` is minimised by the weighted mean of
one of the consensus sets met when sweeping the sorted interval end points, so a single sweep
with running sums gives the global optimum in O(K log K).
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["adaptive_voting", "adaptive_voting_columns", "clique_translation"]


@njit(cache=True)
def _stable_argsort(x):
    """``np.argsort(x, kind="mergesort")`` (a stable sort: the same permutation); an insertion
    sort below 64 elements, whose allocations and recursion would dominate."""
    m = x.shape[0]
    if m > 64:
        return np.argsort(x, kind="mergesort")
    idx = np.arange(m)
    for e in range(1, m):
        v = idx[e]
        xv = x[v]
        f = e - 1
        while f >= 0 and x[idx[f]] > xv:
            idx[f + 1] = idx[f]
            f -= 1
        idx[f + 1] = v
    return idx


@njit(cache=True)
def _vote(values, bounds, cbar2):
    k = values.shape[0]
    ends = np.empty(2 * k)
    kind = np.empty(2 * k, dtype=np.int64)   # 0 = opens, 1 = closes (opens sort first at ties)
    who = np.empty(2 * k, dtype=np.int64)
    r = np.sqrt(cbar2)
    for i in range(k):
        ends[2 * i] = values[i] - bounds[i] * r
        kind[2 * i] = 0
        who[2 * i] = i
        ends[2 * i + 1] = values[i] + bounds[i] * r
        kind[2 * i + 1] = 1
        who[2 * i + 1] = i
    # sort by (end value, kind): opening before closing at equal values
    idx = _stable_argsort(ends)
    # fix ties: stable sort keeps 2i before 2i+1 only within one measurement; enforce opens first
    e = 0
    while e < 2 * k:
        f = e
        while f + 1 < 2 * k and ends[idx[f + 1]] == ends[idx[e]]:
            f += 1
        if f > e:
            seg = idx[e:f + 1].copy()
            o = 0
            for g in range(seg.shape[0]):
                if kind[seg[g]] == 0:
                    idx[e + o] = seg[g]
                    o += 1
            for g in range(seg.shape[0]):
                if kind[seg[g]] == 1:
                    idx[e + o] = seg[g]
                    o += 1
        e = f + 1
    sw = 0.0
    swv = 0.0
    swvv = 0.0
    cnt = 0
    best_cost = np.inf
    best_x = values[0] if k > 0 else 0.0
    for e in range(2 * k):
        i = who[idx[e]]
        w = 1.0 / (bounds[i] * bounds[i])
        if kind[idx[e]] == 0:
            sw += w
            swv += w * values[i]
            swvv += w * values[i] * values[i]
            cnt += 1
        else:
            sw -= w
            swv -= w * values[i]
            swvv -= w * values[i] * values[i]
            cnt -= 1
            if cnt == 0:
                sw = 0.0
                swv = 0.0
                swvv = 0.0
        if cnt > 0:
            # every set evaluated is a consensus set, its formula cost bounds the TLS cost at
            # its mean from above, and the optimum's own consensus set is among them
            x = swv / sw
            cost = max(swvv - 2.0 * x * swv + x * x * sw, 0.0) + (k - cnt) * cbar2
            if cost < best_cost:
                best_cost = cost
                best_x = x
    return best_x, best_cost


@njit(cache=True)
def _vote_columns(values, bound, cbar2):
    k, d = values.shape
    est = np.empty(d)
    inl = np.ones(k, dtype=np.bool_)
    b = np.full(k, bound)
    lim = bound * np.sqrt(cbar2) * (1 + 1e-12)
    for c in range(d):
        col = values[:, c].copy()
        est[c], _ = _vote(col, b, cbar2)
        for i in range(k):
            if abs(col[i] - est[c]) > lim:
                inl[i] = False
    return est, inl


@njit(cache=True)
def clique_translation(src, dst, clique, R, scale, bound, cbar2, t_out):
    """Translation of a clique by component-wise adaptive voting, in one compiled call
    (TEASER's translation step): the measurements are ``dst_c - scale R src_c`` over the ids
    ``c`` of ``clique``, each component voted with the one ``bound`` (> 0) as in
    :func:`adaptive_voting_columns`. Writes the estimate into ``t_out`` (3,) and returns the
    ids of ``clique`` (in its order) within ``bound sqrt(cbar2)`` of it in every component."""
    k = clique.shape[0]
    values = np.empty((k, 3))
    for p in range(k):
        c = clique[p]
        for d in range(3):
            values[p, d] = dst[c, d] - scale * (src[c, 0] * R[d, 0] + src[c, 1] * R[d, 1]
                                                + src[c, 2] * R[d, 2])
    est, inl = _vote_columns(values, bound, cbar2)
    for d in range(3):
        t_out[d] = est[d]
    return clique[inl]


def adaptive_voting_columns(values: np.ndarray, bound: float, cbar2: float = 1.0
                            ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`adaptive_voting` of each column of ``values`` (K, D) with one bound.

    Returns
    -------
    estimate : ndarray, shape (D,)
    inliers : ndarray of bool, shape (K,)
        Inlier in every column.
    """
    v = np.ascontiguousarray(values, dtype=np.float64)
    if len(v) == 0:
        return np.full(v.shape[1], np.nan), np.zeros(0, dtype=bool)
    return _vote_columns(v, max(float(bound), 1e-15), float(cbar2))


def adaptive_voting(values: np.ndarray, bounds: np.ndarray | float, cbar2: float = 1.0
                    ) -> tuple[float, np.ndarray]:
    """Globally optimal TLS estimate of a scalar from bounded measurements.

    Parameters
    ----------
    values : ndarray, shape (K,)
        Measurements.
    bounds : ndarray, shape (K,), or float
        Inlier bound of each measurement (> 0), same units as ``values``.
    cbar2 : float
        TLS truncation (squared, in units of the bound); 1 means "inside the bound".

    Returns
    -------
    estimate : float
        The minimiser (the weighted mean of the best consensus set).
    inliers : ndarray of bool, shape (K,)
        ``|values - estimate| <= bounds * sqrt(cbar2)``.
    """
    v = np.ascontiguousarray(values, dtype=np.float64).ravel()
    b = (np.full(v.shape, float(bounds)) if np.ndim(bounds) == 0
         else np.ascontiguousarray(bounds, dtype=np.float64).ravel())
    if v.size == 0:
        return float("nan"), np.zeros(0, dtype=bool)
    b = np.maximum(b, 1e-15)
    x, _ = _vote(v, b, float(cbar2))
    return float(x), np.abs(v - x) <= b * np.sqrt(cbar2) * (1 + 1e-12)
