"""Voxel-grid downsampling (points and normals averaged per voxel)."""
from __future__ import annotations

import numpy as np

from ..transforms import grid_keys, unit

__all__ = ["voxel_downsample"]


def voxel_downsample(points: np.ndarray, voxel_mm: float, normals: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """Replace the points of every occupied voxel by their centroid.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm
    voxel_mm : float
        Voxel edge length, mm (grid anchored at the origin, so results do not depend on the
        cloud's extent).
    normals : ndarray, shape (N, 3), optional
        Averaged per voxel and renormalised (orient them consistently first).

    Returns
    -------
    centroids : ndarray, shape (M, 3)
    normals : ndarray, shape (M, 3) or None
    inverse : ndarray, shape (N,), int
        Voxel index of every input point (``centroids[inverse]`` is each point's voxel).
    """
    P = np.asarray(points, dtype=np.float64)
    if len(P) == 0:
        return P.reshape(0, 3), None if normals is None else np.empty((0, 3)), np.empty(0, np.int64)
    _, keys, _ = grid_keys(np.floor(P / voxel_mm).astype(np.int64))
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    m = len(counts)
    C = np.empty((m, 3))
    for d in range(3):
        C[:, d] = np.bincount(inverse, weights=P[:, d], minlength=m) / counts
    N = None
    if normals is not None:
        Nn = np.asarray(normals, dtype=np.float64)
        N = np.empty((m, 3))
        for d in range(3):
            N[:, d] = np.bincount(inverse, weights=Nn[:, d], minlength=m)
        N = unit(N, eps=1e-300)  # a zero row stays zero
    return C, N, inverse
