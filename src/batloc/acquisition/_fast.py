"""Small compiled loops for the per-view hot path.

A rigid transform of (N, 3) points by BLAS (``P @ R.T``) is a skinny matrix product whose
threads contend with the neighbour kernel's on a 2-core machine (measured: 80 ms instead of
0.5 ms for 200k points); this plain loop takes ~1 ms and needs no thread pool.
"""
from __future__ import annotations

import functools

import numpy as np
from numba import njit

__all__ = ["transform_points", "cylinder_coords", "warm_up"]


@njit(cache=True)
def _transform(P, R, t):
    n = P.shape[0]
    out = np.empty((n, 3))
    for i in range(n):
        x, y, z = P[i, 0], P[i, 1], P[i, 2]
        for d in range(3):
            out[i, d] = R[d, 0] * x + R[d, 1] * y + R[d, 2] * z + t[d]
    return out


def transform_points(T: np.ndarray, points: np.ndarray, *, rotate_only: bool = False) -> np.ndarray:
    """``T`` (4, 4) applied to ``points`` (N, 3) -> (N, 3); ``rotate_only`` for directions (normals)."""
    T = np.asarray(T, dtype=np.float64)
    t = np.zeros(3) if rotate_only else np.ascontiguousarray(T[:3, 3])
    return _transform(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(T[:3, :3]), t)


@njit(cache=True)
def _cyl(P, R, t, r_max2, z_lo, z_hi):
    n = P.shape[0]
    Q = np.empty((n, 3))
    inside = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        x, y, z = P[i, 0], P[i, 1], P[i, 2]
        qx = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
        qy = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
        qz = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
        Q[i, 0], Q[i, 1], Q[i, 2] = qx, qy, qz
        # NaN coordinates fail every comparison: never inside
        inside[i] = (qx * qx + qy * qy < r_max2) and (qz > z_lo) and (qz < z_hi)
    return Q, inside


def cylinder_coords(T_camera_to_object: np.ndarray, points: np.ndarray, radius: float, z_lo: float,
                    z_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) mapped by ``T_camera_to_object`` and whether they lie in the cylinder
    ``x^2 + y^2 < radius^2, z_lo < z < z_hi`` (object frame, mm). Returns (Q (N, 3), inside (N,))."""
    T = np.asarray(T_camera_to_object, dtype=np.float64)
    return _cyl(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(T[:3, :3]),
                np.ascontiguousarray(T[:3, 3]), float(radius) ** 2, float(z_lo), float(z_hi))


@functools.lru_cache(maxsize=None)
def warm_up() -> None:
    """Load the compiled kernels (numba's on-disk cache) and Open3D once per process (~1-2 s the
    first time, free afterwards), so that the first view is not charged for it."""
    import open3d  # noqa: F401  (DBSCAN)

    from ._neighbours import estimate_spacing, knn_stats

    P = np.random.default_rng(0).uniform(0.0, 10.0, (64, 3))
    cylinder_coords(np.eye(4), P, 5.0, -1.0, 11.0)
    transform_points(np.eye(4), P)
    knn_stats(P, 4, 2.0)
    estimate_spacing(P)
