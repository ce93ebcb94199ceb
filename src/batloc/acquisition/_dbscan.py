"""DBSCAN on a uniform grid, for 3-D points (private).

Density-based clustering (Ester, Kriegel, Sander & Xu, "A density-based algorithm for
discovering clusters in large spatial databases with noise", KDD 1996): a point with at least
``min_points`` points (itself included) closer than ``eps`` is a core point; core points closer
than ``eps`` to one another are one cluster; a point that is not a core point joins the cluster of
a core point closer than ``eps`` (a border point), or is noise.

The search runs over the cells of a grid at least ``eps`` wide (each point's neighbours lie in
the 27 cells around its own), compiled: counting, joining core points (union-find) and placing
the border points are each one pass over the neighbours. It gives Open3D's
``cluster_dbscan`` labels: the same clusters, numbered in the same order (by their first core
point in input order), and a border point within ``eps`` of core points of two clusters goes, as
there, to the lowest-numbered one (Open3D expands one cluster after the other, and the first to
reach a border point keeps it). tests/test_dbscan.py checks the two against each other.
On a merged twin scan's voxel centroids (20,098 points, ~18 neighbours each, eps 6.9 mm) it takes
15 ms where Open3D's takes 25 (the module mask 25 against 39 ms in the cell service's job after the last view,
where Open3D's OpenMP threads follow BCPD's): counting stops at ``min_points``, and each pair of
core points is joined once.
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["grid_dbscan"]


@njit(cache=True, nogil=True, boundscheck=False)
def _find(parent, i):  # pragma: no cover
    while parent[i] != i:
        parent[i] = parent[parent[i]]  # path halving
        i = parent[i]
    return i


@njit(cache=True, nogil=True, boundscheck=False)
def _labels_sorted(P, order, start, lo, cell, dims, r2, min_points):  # pragma: no cover
    """Labels of the grid-sorted points ``P`` (``order``: sorted row -> input row): clusters
    numbered from 0 by their first core point in input order, -1 for noise."""
    n = P.shape[0]
    nx, ny, nz = dims[0], dims[1], dims[2]
    cid = np.empty((n, 3), np.int64)
    for t in range(n):
        cid[t, 0] = min(int((P[t, 0] - lo[0]) / cell), nx - 1)
        cid[t, 1] = min(int((P[t, 1] - lo[1]) / cell), ny - 1)
        cid[t, 2] = min(int((P[t, 2] - lo[2]) / cell), nz - 1)
    count = np.zeros(n, np.int64)
    parent = np.arange(n)
    label = np.full(n, -1, np.int64)
    # 0: count neighbours (up to min_points: whether it is a core point), 1: join core points
    # (each pair once: cells after the point's own, and later points of its own cell), then the
    # clusters' numbers, 2: each border point to the lowest-numbered cluster that reaches it (the
    # one Open3D's expansion, cluster after cluster, gives it to)
    for phase in range(3):
        if phase == 2:
            first = np.full(n, n, np.int64)  # per root: its cluster's first core point, input order
            for t in range(n):
                if count[t] >= min_points:
                    r = _find(parent, t)
                    first[r] = min(first[r], order[t])
            roots = np.flatnonzero(first < n)
            rank = np.full(n, -1, np.int64)
            rank[roots[np.argsort(first[roots])]] = np.arange(len(roots))
            for t in range(n):
                if count[t] >= min_points:
                    label[t] = rank[_find(parent, t)]
        for t in range(n):
            if phase == 1 and count[t] < min_points:
                continue
            if phase == 2 and count[t] >= min_points:
                continue
            ci, cj, ck = cid[t, 0], cid[t, 1], cid[t, 2]
            own = (ci * ny + cj) * nz + ck
            for i in range(max(ci - 1, 0), min(ci + 1, nx - 1) + 1):
                for j in range(max(cj - 1, 0), min(cj + 1, ny - 1) + 1):
                    for k in range(max(ck - 1, 0), min(ck + 1, nz - 1) + 1):
                        c = (i * ny + j) * nz + k
                        if phase == 0 and count[t] >= min_points:
                            break
                        if phase == 1 and c < own:
                            continue
                        for u in range(start[c], start[c + 1]):
                            if phase == 1 and ((c == own and u <= t) or count[u] < min_points):
                                continue
                            if phase == 2 and (count[u] < min_points or (0 <= label[t] <= label[u])):
                                continue
                            dx, dy, dz = P[u, 0] - P[t, 0], P[u, 1] - P[t, 1], P[u, 2] - P[t, 2]
                            if dx * dx + dy * dy + dz * dz >= r2:
                                continue
                            if phase == 0:
                                count[t] += 1
                                if count[t] >= min_points:
                                    break
                            elif phase == 1:
                                a, b = _find(parent, t), _find(parent, u)
                                if a != b:
                                    if a < b:
                                        parent[b] = a
                                    else:
                                        parent[a] = b
                            else:
                                label[t] = label[u]
    return label


def grid_dbscan(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    """DBSCAN labels (module docstring), numbered from 0 by each cluster's first core point in
    input order, -1 for noise.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm
    eps : float
        Neighbourhood radius (strictly closer counts), mm.
    min_points : int
        Points (itself included) closer than ``eps`` that make a core point.

    Returns
    -------
    labels : ndarray, shape (N,), int64
    """
    from ..registration._gridknn import Grid

    P = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) == 0:
        return np.zeros(0, np.int64)
    if not (np.isfinite(eps) and eps > 0):
        raise ValueError(f"eps must be a positive distance, not {eps!r}")
    g = Grid.build(P, cell=float(eps))  # cells at least eps wide: the neighbours are in the 27 around
    out = np.empty(len(P), np.int64)
    out[g.order] = _labels_sorted(g.P, g.order, g.start, g.lo, float(g.cell), g.dims, float(eps) ** 2,
                                  int(min_points))
    return out
