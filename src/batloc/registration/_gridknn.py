"""Exact k-nearest-neighbour search within a radius on a uniform grid, for 3-D points (private).

What ``cKDTree(P).query(Q, k, distance_upper_bound=radius)`` gives (the indices of the ``k``
nearest points of ``P`` closer than ``radius`` to each query, nearest first, ``len(P)`` where
fewer are found), by a compiled search over grid cells: the cells around the query's are read in
Chebyshev shells of growing size until the ``k``-th best distance (or the radius) is no farther
than the nearest cell not yet read, so the result is exact whatever the cell size (the size only
sets the speed). On the fine stage's surfaces (BCPD's neighbour lists, the along-stack
correspondences) it is 2-4x faster than the KD-tree's query, whose heap of ``k`` candidates per
query dominates for small ``k`` on 3-D data. Points at equal distance may come in another order
than the KD-tree's (or, tied at the ``k``-th place, another one of them).

The kernel releases the GIL: a caller may cut the queries into ranges searched on threads
(``mapper``, e.g. the E-step's fixed ranges); each query's answer does not depend on the cut.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["Grid", "grid_knn"]

#: at most this many cells per indexed point (a coarser grid above)
MAX_CELLS_PER_POINT = 8
#: points per occupied cell the cell size aims at, for a point set spread over a surface
POINTS_PER_CELL = 6.0


@dataclass(frozen=True)
class Grid:
    """Points sorted into the cells of a uniform grid: ``order`` (sorted row -> input row),
    ``P`` the sorted points, ``start`` (cells + 1) the first sorted row of each cell (cells numbered
    ``(i * ny + j) * nz + k``), ``lo`` the grid's corner, ``cell`` its size, ``dims`` (3,)."""

    order: np.ndarray
    P: np.ndarray
    start: np.ndarray
    lo: np.ndarray
    cell: float
    dims: np.ndarray

    @classmethod
    def build(cls, points: np.ndarray, cell: float | None = None) -> Grid:
        """Index ``points`` (n, 3); ``cell`` None: a size for about ``POINTS_PER_CELL`` points per
        occupied cell of a surface spanning the bounding box."""
        P = np.ascontiguousarray(points, dtype=np.float64)
        lo = P.min(axis=0)
        ext = np.maximum(P.max(axis=0) - lo, 1e-12)
        if cell is None or not cell > 0:
            area = 2.0 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2])
            cell = float(np.sqrt(area * POINTS_PER_CELL / max(len(P), 1)))
        cell = max(float(cell), float(np.prod(ext) / (MAX_CELLS_PER_POINT * max(len(P), 1))) ** (1.0 / 3.0),
                   float(ext.max()) * 1e-6)
        dims = (np.floor(ext / cell).astype(np.int64) + 1)
        c = np.minimum(np.floor((P - lo) / cell).astype(np.int64), dims - 1)
        key = (c[:, 0] * dims[1] + c[:, 1]) * dims[2] + c[:, 2]
        order = np.argsort(key, kind="stable")
        start = np.searchsorted(key[order], np.arange(int(np.prod(dims)) + 1)).astype(np.int64)
        return cls(order.astype(np.int64), np.ascontiguousarray(P[order]), start, lo, cell, dims)


@njit(cache=True, nogil=True, boundscheck=False)
def _knn_kernel(Q, P, start, lo, cell, dims, k, r2, bd, bi):  # pragma: no cover
    """``bd``/``bi`` (len(Q), k): squared distances and sorted-point rows of the ``k`` nearest
    (``inf`` / -1 where fewer than ``k`` lie within ``r2``)."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    for q in range(Q.shape[0]):
        px, py, pz = Q[q, 0], Q[q, 1], Q[q, 2]
        ux, uy, uz = (px - lo[0]) / cell, (py - lo[1]) / cell, (pz - lo[2]) / cell
        ci, cj, ck = int(np.floor(ux)), int(np.floor(uy)), int(np.floor(uz))
        m = 0
        # the first shell that reaches the grid (a query outside it skips the empty ones)
        s = max(0, -ci, ci - (nx - 1), -cj, cj - (ny - 1), -ck, ck - (nz - 1))
        while True:
            i0, i1 = max(ci - s, 0), min(ci + s, nx - 1)
            j0, j1 = max(cj - s, 0), min(cj + s, ny - 1)
            k0, k1 = max(ck - s, 0), min(ck + s, nz - 1)
            for i in range(i0, i1 + 1):
                edge_i = i == ci - s or i == ci + s
                for j in range(j0, j1 + 1):
                    edge = edge_i or j == cj - s or j == cj + s
                    kk = k0
                    while kk <= k1:
                        if not edge and kk != ck - s and kk != ck + s:
                            kk = ck + s  # the shell's far face along z: the cells between were read
                            if kk > k1:
                                break
                        c = (i * ny + j) * nz + kk
                        for t in range(start[c], start[c + 1]):
                            dx, dy, dz = P[t, 0] - px, P[t, 1] - py, P[t, 2] - pz
                            d2 = dx * dx + dy * dy + dz * dz
                            if d2 >= r2 or (m == k and d2 >= bd[q, k - 1]):
                                continue
                            p = m if m < k else k - 1
                            while p > 0 and bd[q, p - 1] > d2:
                                bd[q, p] = bd[q, p - 1]
                                bi[q, p] = bi[q, p - 1]
                                p -= 1
                            bd[q, p] = d2
                            bi[q, p] = t
                            if m < k:
                                m += 1
                        kk += 1
            # nearest point of any cell outside the shells read so far
            gap = min(ux - (ci - s), (ci + s + 1) - ux, uy - (cj - s), (cj + s + 1) - uy,
                      uz - (ck - s), (ck + s + 1) - uz) * cell
            covered = ci - s <= 0 and cj - s <= 0 and ck - s <= 0 and ci + s >= nx - 1 and cj + s >= ny - 1 \
                and ck + s >= nz - 1
            if covered:
                break
            if gap > 0.0:
                g2 = gap * gap
                if g2 >= r2 or (m == k and bd[q, k - 1] <= g2):
                    break
            s += 1
        for p in range(m, k):
            bd[q, p] = np.inf
            bi[q, p] = -1


def grid_knn(grid: Grid, queries: np.ndarray, k: int, radius: float = np.inf, mapper=None,
             return_distance: bool = False):
    """The ``k`` nearest indexed points within ``radius`` of each query (module docstring).

    Parameters
    ----------
    grid : Grid
    queries : ndarray, shape (n, 3)
    k : int
        Neighbours per query (at most the number of indexed points).
    radius : float
        Only points closer than this (strictly).
    mapper : callable, optional
        ``mapper(fn, n, work)`` calls ``fn(lo, hi)`` over ranges covering ``range(n)`` (on threads,
        say; ``work`` the size of the job); None: one call over all queries.

    Returns
    -------
    idx : ndarray (n, k) of int64
        Input rows of the neighbours, nearest first; ``len(points)`` where fewer were found.
    dist : ndarray (n, k)
        With ``return_distance``: their distances (``inf`` where none).
    """
    Q = np.ascontiguousarray(queries, dtype=np.float64)
    n = len(Q)
    k = int(min(k, len(grid.P)))
    bd = np.empty((n, k))
    bi = np.empty((n, k), dtype=np.int64)
    r2 = float(radius) ** 2 if np.isfinite(radius) else np.inf

    def part(lo, hi):
        _knn_kernel(Q[lo:hi], grid.P, grid.start, grid.lo, grid.cell, grid.dims, k, r2, bd[lo:hi], bi[lo:hi])

    if mapper is None:
        part(0, n)
    else:
        mapper(part, n, n * k * 8)
    found = bi >= 0
    idx = np.where(found, grid.order[np.where(found, bi, 0)], len(grid.P))
    if return_distance:
        return idx, np.sqrt(bd)
    return idx
