"""The crop cylinder test on many points, and the one-time warm-up of the compiled kernels.

Points are moved with :func:`batloc.transforms.apply`, which avoids BLAS (see its notes).
"""
from __future__ import annotations

import functools

import numpy as np

from ..transforms import apply

__all__ = ["cylinder_coords", "warm_up"]


def cylinder_coords(T_camera_to_object: np.ndarray, points: np.ndarray, radius: float, z_lo: float,
                    z_hi: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (N, 3) mapped by ``T_camera_to_object`` and whether they lie in the cylinder
    ``x^2 + y^2 < radius^2, z_lo < z < z_hi`` (object frame, mm; NaN points are outside).

    Returns
    -------
    Q : ndarray, shape (N, 3)
    inside : ndarray of bool, shape (N,)
    """
    Q = apply(T_camera_to_object, points)
    z = Q[:, 2]
    with np.errstate(invalid="ignore"):
        inside = (Q[:, 0] * Q[:, 0] + Q[:, 1] * Q[:, 1] < float(radius) ** 2) & (z > z_lo) & (z < z_hi)
    return Q, inside


@functools.cache
def warm_up() -> None:
    """Load the compiled neighbour kernel (numba's on-disk cache; compiled on the very first run)
    and Open3D once per process (~1-2 s the first time, free afterwards), so that the first view
    is not charged for it."""
    import open3d  # noqa: F401  (DBSCAN)

    from ._neighbours import estimate_spacing, knn_stats

    P = np.random.default_rng(0).uniform(0.0, 10.0, (64, 3))
    knn_stats(P, 4, 2.0)
    estimate_spacing(P)
