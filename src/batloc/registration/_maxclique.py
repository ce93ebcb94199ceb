"""Maximum clique on a bitset graph: k-core pruning, a greedy heuristic and an exact branch and bound.

The scheme follows the parallel maximum clique (PMC) solver that TEASER++ uses
(Rossi et al. 2015): a core decomposition bounds the clique size (``omega <= max core + 1``)
and orders the vertices; a greedy pass seeded from the highest-core vertices gives a lower
bound; the exact search visits vertices in degeneracy order and explores only their later
neighbours of high enough core number, with a greedy-colouring bound (Tomita's MCQ, on
bitsets as in San Segundo's BBMC). Both searches honour a wall-clock limit.

All returned ids are the graph's own vertex ids (row indices of the adjacency bitset); no
1-based/0-based conversion happens anywhere (upstream's KCORE_HEU returned ids shifted by -1).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit

from ._bits import lowest_bit_index, popcount64, popcount_row

__all__ = ["CliqueResult", "core_numbers", "max_clique", "is_clique"]


@dataclass(frozen=True)
class CliqueResult:
    """Result of :func:`max_clique`.

    Attributes
    ----------
    vertices : ndarray of int64, shape (K,)
        Vertex ids of the clique, ascending.
    max_core : int
        Largest core number of the graph (so ``K <= max_core + 1``).
    optimal : bool
        True when the clique is proven maximum (exact search completed, or ``K == max_core + 1``).
    timed_out : bool
        True when the time limit or the step budget stopped the search.
    steps : int
        Branch steps the exact search took (0: it did not run).
    """

    vertices: np.ndarray
    max_core: int
    optimal: bool
    timed_out: bool
    steps: int = 0


@njit(cache=True)
def _now():
    with numba.objmode(t="float64"):
        t = time.perf_counter()
    return t


@njit(cache=True)
def _cores(adj):
    """Batagelj-Zaversnik core decomposition; returns (core (N,), order (N,) degeneracy order)."""
    n, nw = adj.shape
    deg = np.empty(n, dtype=np.int64)
    md = 0
    for v in range(n):
        deg[v] = popcount_row(adj[v])
        if deg[v] > md:
            md = deg[v]
    bins = np.zeros(md + 1, dtype=np.int64)
    for v in range(n):
        bins[deg[v]] += 1
    start = 0
    for d in range(md + 1):
        c = bins[d]
        bins[d] = start
        start += c
    pos = np.empty(n, dtype=np.int64)
    vert = np.empty(n, dtype=np.int64)
    for v in range(n):
        pos[v] = bins[deg[v]]
        vert[pos[v]] = v
        bins[deg[v]] += 1
    for d in range(md, 0, -1):
        bins[d] = bins[d - 1]
    bins[0] = 0
    for i in range(n):
        v = vert[i]
        dv = deg[v]
        for w in range(nw):
            x = adj[v, w]
            while x != 0:
                u = w * 64 + lowest_bit_index(x)
                x &= x - np.uint64(1)
                du = deg[u]
                if du > dv:
                    pu = pos[u]
                    pw = bins[du]
                    wv = vert[pw]
                    if u != wv:
                        pos[u] = pw
                        vert[pu] = wv
                        pos[wv] = pu
                        vert[pw] = u
                    bins[du] += 1
                    deg[u] = du - 1
    return deg, vert


@njit(cache=True)
def _alive_mask(core, kmin, nw):
    m = np.zeros(nw, dtype=np.uint64)
    one = np.uint64(1)
    for v in range(core.shape[0]):
        if core[v] >= kmin:
            m[v >> 6] |= one << np.uint64(v & 63)
    return m


@njit(cache=True)
def _greedy(adj, core, order, deadline):
    """PMC-style greedy: from each vertex (highest core first) add the candidate of largest
    core number until no candidate is left. Returns (clique ids, size, timed_out)."""
    n, nw = adj.shape
    max_core = 0
    for v in range(n):
        if core[v] > max_core:
            max_core = core[v]
    best = np.empty(max_core + 1, dtype=np.int64)
    cur = np.empty(max_core + 1, dtype=np.int64)
    best_size = 0
    alive = _alive_mask(core, 0, nw)
    P = np.empty(nw, dtype=np.uint64)
    timed_out = False
    for idx in range(n - 1, -1, -1):
        v = order[idx]
        if core[v] + 1 <= best_size:
            break  # order is by non-decreasing core: nobody left can beat best
        if (idx & 63) == 0 and _now() > deadline:
            timed_out = True
            break
        size = 1
        cur[0] = v
        for w in range(nw):
            P[w] = adj[v, w] & alive[w]
        while True:
            bu = -1
            bc = -1
            for w in range(nw):
                x = P[w]
                while x != 0:
                    u = w * 64 + lowest_bit_index(x)
                    x &= x - np.uint64(1)
                    if core[u] > bc:
                        bc = core[u]
                        bu = u
            if bu < 0:
                break
            cur[size] = bu
            size += 1
            for w in range(nw):
                P[w] &= adj[bu, w]
        if size > best_size:
            best_size = size
            best[:size] = cur[:size]
            alive = _alive_mask(core, best_size, nw)
            if best_size == max_core + 1:
                break
    return best[:best_size].copy(), timed_out


@njit(cache=True)
def _colour(adj, P, nw, kmin, ordbuf, colbuf, off, U, Q):
    """Greedy sequential colouring of the set ``P``; store (vertex, colour) for colours >= kmin
    at ``off`` in ascending colour order; return how many were stored."""
    for w in range(nw):
        U[w] = P[w]
    k = 0
    cnt = 0
    remaining = 0
    for w in range(nw):
        remaining += popcount64(U[w]) if U[w] != 0 else 0
    while remaining > 0:
        k += 1
        for w in range(nw):
            Q[w] = U[w]
        for w in range(nw):
            while Q[w] != 0:
                b = lowest_bit_index(Q[w])
                v = w * 64 + b
                bit = np.uint64(1) << np.uint64(b)
                U[w] &= ~bit
                Q[w] &= ~bit
                for ww in range(w, nw):
                    Q[ww] &= ~adj[v, ww]
                remaining -= 1
                if k >= kmin:
                    ordbuf[off + cnt] = v
                    colbuf[off + cnt] = k
                    cnt += 1
    return cnt


@njit(cache=True)
def _exact(adj, core, order, init, deadline, max_steps):
    """Exact maximum clique by branch and bound, seeded with the clique ``init``, for at most
    ``max_steps`` branch steps (0: no bound) and until ``deadline``.
    Returns (clique ids, stopped, steps)."""
    n, nw = adj.shape
    max_core = 0
    for v in range(n):
        if core[v] > max_core:
            max_core = core[v]
    cap_depth = max_core + 2
    best_size = init.shape[0]
    best = np.empty(cap_depth, dtype=np.int64)
    best[:best_size] = init
    if best_size >= max_core + 1:
        return best[:best_size].copy(), False, 0
    Pst = np.zeros((cap_depth, nw), dtype=np.uint64)
    off = np.zeros(cap_depth + 1, dtype=np.int64)
    length = np.zeros(cap_depth, dtype=np.int64)
    pos = np.zeros(cap_depth, dtype=np.int64)
    cur = np.empty(cap_depth, dtype=np.int64)
    cap = 4 * (max_core + 2) * 8 + 64
    ordbuf = np.empty(cap, dtype=np.int64)
    colbuf = np.empty(cap, dtype=np.int64)
    U = np.empty(nw, dtype=np.uint64)
    Q = np.empty(nw, dtype=np.uint64)
    done = np.zeros(nw, dtype=np.uint64)
    alive = _alive_mask(core, best_size, nw)
    alive_size = best_size
    steps = 0
    timed_out = False
    for oi in range(n):
        v = order[oi]
        if core[v] + 1 > best_size:
            for w in range(nw):
                Pst[0, w] = adj[v, w] & alive[w] & ~done[w]
            cnt0 = popcount_row(Pst[0])
            if cnt0 + 1 > best_size:
                cur[0] = v
                depth = 0
                off[0] = 0
                if cap < cnt0 + 1:
                    cap = 2 * (cnt0 + 1)
                    ordbuf = np.empty(cap, dtype=np.int64)
                    colbuf = np.empty(cap, dtype=np.int64)
                length[0] = _colour(adj, Pst[0], nw, best_size, ordbuf, colbuf, 0, U, Q)
                pos[0] = length[0] - 1
                while depth >= 0:
                    steps += 1
                    if max_steps > 0 and steps > max_steps:
                        timed_out = True
                        break
                    if (steps & 1023) == 0 and _now() > deadline:
                        timed_out = True
                        break
                    d = depth
                    k = pos[d]
                    if k < 0:
                        depth -= 1
                        continue
                    u = ordbuf[off[d] + k]
                    c = colbuf[off[d] + k]
                    if d + 1 + c <= best_size:
                        depth -= 1
                        continue
                    pos[d] = k - 1
                    cnt = 0
                    for w in range(nw):
                        x = Pst[d, w] & adj[u, w]
                        Pst[d + 1, w] = x
                        if x != 0:
                            cnt += popcount64(x)
                    Pst[d, u >> 6] &= ~(np.uint64(1) << np.uint64(u & 63))
                    cur[d + 1] = u
                    if cnt == 0:
                        if d + 2 > best_size:
                            best_size = d + 2
                            best[:best_size] = cur[:best_size]
                        continue
                    if d + 2 + cnt <= best_size:
                        continue
                    o = off[d] + length[d]
                    if o + cnt + 1 > cap:
                        newcap = 2 * (o + cnt + 1)
                        nb = np.empty(newcap, dtype=np.int64)
                        nc = np.empty(newcap, dtype=np.int64)
                        nb[:o] = ordbuf[:o]
                        nc[:o] = colbuf[:o]
                        ordbuf = nb
                        colbuf = nc
                        cap = newcap
                    off[d + 1] = o
                    # at frame d + 1 (clique size d + 2) a colour c helps only if d + 2 + c > best
                    kmin = best_size - d - 1
                    length[d + 1] = _colour(adj, Pst[d + 1], nw, kmin, ordbuf, colbuf, o, U, Q)
                    pos[d + 1] = length[d + 1] - 1
                    depth = d + 1
                if timed_out:
                    break
                if best_size >= max_core + 1:
                    break
                if best_size != alive_size:  # the mask depends on the bound alone
                    alive = _alive_mask(core, best_size, nw)
                    alive_size = best_size
        done[v >> 6] |= np.uint64(1) << np.uint64(v & 63)
    return best[:best_size].copy(), timed_out, steps


@njit(cache=True)
def _search(adj, exact, deadline, max_steps):
    """Cores, the greedy clique and, when ``exact`` and it is not proven maximum, the branch and
    bound, in one compiled call. Returns (clique ids ascending, max core, optimal, timed_out,
    steps)."""
    core, order = _cores(adj)
    max_core = core.max()
    clique, timed_out = _greedy(adj, core, order, deadline)
    optimal = clique.shape[0] == max_core + 1
    steps = 0
    if exact and not optimal and not timed_out:
        clique, timed_out, steps = _exact(adj, core, order, clique, deadline, max_steps)
        optimal = not timed_out
    return np.sort(clique), max_core, optimal, timed_out, steps


def core_numbers(adj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Core number of every vertex and a degeneracy order.

    Parameters
    ----------
    adj : ndarray of uint64, shape (N, W)
        Symmetric adjacency bitset.

    Returns
    -------
    core : ndarray of int64, shape (N,)
    order : ndarray of int64, shape (N,)
        Vertices by non-decreasing core number (the peeling order).
    """
    return _cores(adj)


def max_clique(adj: np.ndarray, exact: bool = True, time_limit_s: float = 10.0,
               max_steps: int | None = None) -> CliqueResult:
    """Maximum clique of a graph given as an adjacency bitset.

    Parameters
    ----------
    adj : ndarray of uint64, shape (N, W)
        Symmetric adjacency bitset (no self-loops).
    exact : bool
        True: prove optimality by branch and bound (unless the time limit stops it).
        False: k-core pruned greedy heuristic only.
    time_limit_s : float
        Wall-clock bound on the whole search, seconds; the best clique found so far is
        returned (``timed_out=True``) when it is reached.
    max_steps : int, optional
        Bound on the exact search's branch steps (count; None: none). Unlike the wall clock it
        stops at the same clique whatever the machine's load, so a run is repeatable.

    Returns
    -------
    CliqueResult
    """
    n = adj.shape[0]
    if n == 0:
        return CliqueResult(np.zeros(0, dtype=np.int64), 0, True, False)
    deadline = time.perf_counter() + float(time_limit_s)
    clique, max_core, optimal, timed_out, steps = _search(adj, bool(exact), deadline, int(max_steps or 0))
    return CliqueResult(clique, max_core, optimal, timed_out, steps)


def is_clique(adj: np.ndarray, vertices: np.ndarray) -> bool:
    """True when every pair of ``vertices`` is adjacent in ``adj``."""
    v = np.asarray(vertices, dtype=np.int64)
    if len(v) < 2:
        return True
    bits = (adj[v][:, v >> 6] >> (v & 63).astype(np.uint64)) & np.uint64(1)
    sub = bits.astype(bool)
    np.fill_diagonal(sub, True)
    return bool(sub.all())
