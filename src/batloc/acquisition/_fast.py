"""Rigid transforms of many points without BLAS, and the one-time warm-up of the compiled kernels.

``P @ R.T`` on (N, 3) points is a skinny BLAS product whose threads contend with the neighbour
kernel's on a 2-core machine (measured: 80 ms instead of 0.5 ms for 200k points right after
the kernel); ``np.einsum`` runs its own single-threaded loop (a few ms) and needs no thread pool.
"""
from __future__ import annotations

import functools

import numpy as np

__all__ = ["transform_points", "cylinder_coords", "warm_up"]


def transform_points(T: np.ndarray, points: np.ndarray, *, rotate_only: bool = False) -> np.ndarray:
    """``T`` (4, 4) applied to ``points`` (N, 3) -> (N, 3); ``rotate_only`` for directions (normals)."""
    T = np.asarray(T, dtype=np.float64)
    out = np.einsum("ij,kj->ik", np.asarray(points, dtype=np.float64), T[:3, :3])
    if not rotate_only:
        out += T[:3, 3]
    return out


def cylinder_coords(T_camera_to_object: np.ndarray, points: np.ndarray, radius: float, z_lo: float,
                    z_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) mapped by ``T_camera_to_object`` and whether they lie in the cylinder
    ``x^2 + y^2 < radius^2, z_lo < z < z_hi`` (object frame, mm; NaN points are outside).

    Returns
    -------
    Q : ndarray, shape (N, 3)
    inside : ndarray of bool, shape (N,)
    """
    Q = transform_points(T_camera_to_object, points)
    z = Q[:, 2]
    with np.errstate(invalid="ignore"):
        inside = (Q[:, 0] * Q[:, 0] + Q[:, 1] * Q[:, 1] < float(radius) ** 2) & (z > z_lo) & (z < z_hi)
    return Q, inside


@functools.lru_cache(maxsize=None)
def warm_up() -> None:
    """Load the compiled neighbour kernel (numba's on-disk cache; compiled on the very first run)
    and Open3D once per process (~1-2 s the first time, free afterwards), so that the first view
    is not charged for it."""
    import open3d  # noqa: F401  (DBSCAN)

    from ._neighbours import estimate_spacing, knn_stats

    P = np.random.default_rng(0).uniform(0.0, 10.0, (64, 3))
    knn_stats(P, 4, 2.0)
    estimate_spacing(P)
