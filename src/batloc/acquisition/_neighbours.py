"""k-nearest-neighbour statistics on a hashed voxel grid, in one compiled pass.

For every point: the mean distance to its ``k`` nearest neighbours (the statistic of
statistical outlier removal) and the PCA normal of those neighbours (the eigenvector of the
smallest eigenvalue of their covariance). Neighbours are searched in the 27 grid cells around
the point's cell, so the search is exact for every neighbour closer than ``cell`` (mm); a point
with fewer than ``k`` neighbours there counts the missing ones at ``2 * cell`` (it is isolated:
an outlier whatever the exact distance).

Single-threaded on purpose: on the shared 2-core machine a parallel version was no faster
(measured 1.29 s vs 1.18 s wall, 0.51 vs 0.47 s CPU for 8 views at load 6.8) and took three times
as long to compile on a fresh checkout (6 s vs 2 s).

Private to :mod:`batloc.acquisition`.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ..transforms import grid_keys

__all__ = ["knn_stats", "estimate_spacing", "grid_index"]


@njit(cache=True, inline="always")
def _smallest_eigvec(a00, a01, a02, a11, a12, a22):
    """Unit eigenvector of the smallest eigenvalue of a symmetric 3x3 matrix (closed form)."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p2 = b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1
    if p2 <= 1e-30:
        return 0.0, 0.0, 1.0
    p = np.sqrt(p2 / 6.0)
    # det(B / p) / 2
    c00, c01, c02, c11, c12, c22 = b00 / p, a01 / p, a02 / p, b11 / p, a12 / p, b22 / p
    r = 0.5 * (c00 * (c11 * c22 - c12 * c12) - c01 * (c01 * c22 - c12 * c02) + c02 * (c01 * c12 - c11 * c02))
    r = min(1.0, max(-1.0, r))
    phi = np.arccos(r) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)  # smallest eigenvalue
    # rows of (A - lam I); the eigenvector is the largest cross product of two rows
    r0x, r0y, r0z = a00 - lam, a01, a02
    r1x, r1y, r1z = a01, a11 - lam, a12
    r2x, r2y, r2z = a02, a12, a22 - lam
    ax, ay, az = r0y * r1z - r0z * r1y, r0z * r1x - r0x * r1z, r0x * r1y - r0y * r1x
    bx, by, bz = r0y * r2z - r0z * r2y, r0z * r2x - r0x * r2z, r0x * r2y - r0y * r2x
    cx, cy, cz = r1y * r2z - r1z * r2y, r1z * r2x - r1x * r2z, r1x * r2y - r1y * r2x
    na, nb, nc = ax * ax + ay * ay + az * az, bx * bx + by * by + bz * bz, cx * cx + cy * cy + cz * cz
    if na >= nb and na >= nc:
        s = np.sqrt(na)
        if s <= 1e-30:
            return 0.0, 0.0, 1.0
        return ax / s, ay / s, az / s
    if nb >= nc:
        s = np.sqrt(nb)
        return bx / s, by / s, bz / s
    s = np.sqrt(nc)
    if s <= 1e-30:
        return 0.0, 0.0, 1.0
    return cx / s, cy / s, cz / s


@njit(cache=True)
def cell_ranges(u, ukeys, starts, ucells, dims, rs, re):
    """Sorted-point ranges of the 27 cells around occupied cell ``u`` (9 runs of 3 keys)."""
    n_cells = ukeys.shape[0]
    ny, nz = dims[1], dims[2]
    nr = 0
    ci, cj, ck = ucells[u, 0], ucells[u, 1], ucells[u, 2]
    for di in range(-1, 2):
        for dj in range(-1, 2):
            k0 = ((ci + di) * ny + (cj + dj)) * nz + (ck - 1)
            a = np.searchsorted(ukeys, k0)
            b = a
            while b < n_cells and ukeys[b] <= k0 + 2:
                b += 1
            if b > a:
                rs[nr] = starts[a]
                re[nr] = starts[b]
                nr += 1
    return nr


@njit(cache=True)
def _knn_kernel(P, ukeys, starts, ucells, dims, k, cell):
    """``P`` sorted by cell key; ``ukeys``/``starts`` index the occupied cells (ascending)."""
    n = P.shape[0]
    n_cells = ukeys.shape[0]
    meand = np.empty(n)
    normals = np.empty((n, 3))
    far = 2.0 * cell
    for u in range(n_cells):
        bd = np.empty(k + 1)  # k best squared distances (sorted ascending)
        bi = np.empty(k + 1, dtype=np.int64)
        rs = np.empty(9, dtype=np.int64)  # candidate ranges: 9 columns of 3 consecutive keys
        re = np.empty(9, dtype=np.int64)
        nr = cell_ranges(u, ukeys, starts, ucells, dims, rs, re)
        for i in range(starts[u], starts[u + 1]):
            px, py, pz = P[i, 0], P[i, 1], P[i, 2]
            m = 0
            for r in range(nr):
                for j in range(rs[r], re[r]):
                    if j == i:
                        continue
                    dx, dy, dz = P[j, 0] - px, P[j, 1] - py, P[j, 2] - pz
                    d2 = dx * dx + dy * dy + dz * dz
                    if m == k and d2 >= bd[k - 1]:
                        continue
                    q = m if m < k else k - 1
                    while q > 0 and bd[q - 1] > d2:
                        bd[q] = bd[q - 1]
                        bi[q] = bi[q - 1]
                        q -= 1
                    bd[q] = d2
                    bi[q] = j
                    if m < k:
                        m += 1
            tot = 0.0
            for q in range(m):
                tot += np.sqrt(bd[q])
            meand[i] = (tot + (k - m) * far) / k
            # PCA over the point and its neighbours
            sx, sy, sz = px, py, pz
            for q in range(m):
                j = bi[q]
                sx += P[j, 0]
                sy += P[j, 1]
                sz += P[j, 2]
            w = m + 1.0
            mx, my, mz = sx / w, sy / w, sz / w
            a00 = (px - mx) ** 2
            a01 = (px - mx) * (py - my)
            a02 = (px - mx) * (pz - mz)
            a11 = (py - my) ** 2
            a12 = (py - my) * (pz - mz)
            a22 = (pz - mz) ** 2
            for q in range(m):
                j = bi[q]
                ex, ey, ez = P[j, 0] - mx, P[j, 1] - my, P[j, 2] - mz
                a00 += ex * ex
                a01 += ex * ey
                a02 += ex * ez
                a11 += ey * ey
                a12 += ey * ez
                a22 += ez * ez
            if m >= 2:
                x, y, z = _smallest_eigvec(a00, a01, a02, a11, a12, a22)
            else:
                x, y, z = 0.0, 0.0, 0.0
            normals[i, 0], normals[i, 1], normals[i, 2] = x, y, z
    return meand, normals


def grid_index(points: np.ndarray, cell_mm: float):
    """Sort points into a hashed grid of ``cell_mm`` cells.

    Returns
    -------
    order : ndarray (N,), int
        Points sorted by cell key (``points[order]`` is what the kernels read).
    ukeys : ndarray (C,), int
        Occupied cells' keys, ascending (``key = (i * ny + j) * nz + k``).
    starts : ndarray (C + 1,), int
        Cell ``u`` holds sorted points ``starts[u]:starts[u + 1]``.
    ucells : ndarray (C, 3), int
        Occupied cells' integer coordinates (at least 1, so that -1 neighbours exist).
    dims : ndarray (3,), int
    """
    P = np.asarray(points, dtype=np.float64)
    lo = P.min(axis=0)
    cells, keys, dims = grid_keys(np.floor((P - lo) / cell_mm).astype(np.int64), pad=1)
    order = np.argsort(keys, kind="stable")
    ukeys, starts = np.unique(keys[order], return_index=True)
    ucells = cells[order[starts]]
    starts = np.append(starts, len(P)).astype(np.int64)
    return order.astype(np.int64), ukeys, starts, ucells, dims.astype(np.int64)


def knn_stats(points: np.ndarray, k: int, cell_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean distance to the ``k`` nearest neighbours and the PCA normal, per point.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm
    k : int
        Neighbours per point (excluding the point itself).
    cell_mm : float
        Grid cell size; neighbours closer than this are always found (farther ones only within
        the 27 cells around the point: a k-NN search bounded by the block, like a hybrid
        radius/k search). Choose it so that most points have ``k`` neighbours within it
        (e.g. 2.5 x spacing).

    Returns
    -------
    mean_dist : ndarray, shape (N,), mm
    normals : ndarray, shape (N, 3)
        Unit PCA normals, unoriented; zero rows where a point has fewer than 2 neighbours.
    """
    P = np.ascontiguousarray(points, dtype=np.float64)
    n = len(P)
    if n == 0:
        return np.empty(0), np.empty((0, 3))
    order, ukeys, starts, ucells, dims = grid_index(P, cell_mm)
    md_s, nr_s = _knn_kernel(np.ascontiguousarray(P[order]), ukeys, starts, ucells, dims, int(k), float(cell_mm))
    mean_dist = np.empty(n)
    normals = np.empty((n, 3))
    mean_dist[order] = md_s
    normals[order] = nr_s
    return mean_dist, normals


def estimate_spacing(points: np.ndarray, n_samples: int = 1000) -> float:
    """Median nearest-neighbour distance (mm) of up to ``n_samples`` evenly picked points against
    the whole cloud (points (N, 3), mm); 0 for fewer than 2 points."""
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64)
    if len(P) < 2:
        return 0.0
    tree = cKDTree(P, balanced_tree=False, compact_nodes=False)
    d, _ = tree.query(P[:: max(1, len(P) // n_samples)], k=2)
    return float(np.median(d[:, 1]))
