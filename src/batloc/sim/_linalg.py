"""Small dense helpers that avoid BLAS: on a shared, oversubscribed machine a multithreaded BLAS
turns an (N, 3) @ (3, 3) product into a spin-wait (measured 3-4x slower on 2 busy cores), so the
twin's hot paths use einsum, which runs single-threaded in numpy's own loops."""
from __future__ import annotations

import numpy as np

__all__ = ["rotate", "transform_points"]


def rotate(v: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``v @ R.T`` for vectors ``v`` (..., 3) and a 3x3 ``R`` (the upper-left block of a 4x4 is used)."""
    return np.einsum("...j,ij->...i", np.asarray(v, float), np.asarray(R, float)[:3, :3])


def transform_points(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (..., 3): ``R p + t``."""
    T = np.asarray(T, float)
    return rotate(p, T) + T[:3, 3]
