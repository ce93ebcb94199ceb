"""The calibrations' pose parametrisation: rotation vectors, small motions, pose averaging (the
other geometry, Kabsch included, is :mod:`batloc.transforms`')."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..transforms import make_transform, project_to_so3

__all__ = ["rotvec_to_matrix", "matrix_to_rotvec", "mean_pose", "perturb"]


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation vector(s) (..., 3) in radians to matrices (..., 3, 3)."""
    return Rotation.from_rotvec(np.asarray(v, dtype=float)).as_matrix()


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix/matrices (..., 3, 3) to rotation vector(s) (..., 3) in radians."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)[..., :3, :3]).as_rotvec()


def perturb(T0: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``T0`` left-multiplied by the small motion ``p = (rotvec (3), translation (3))``:
    rotation ``exp(p[:3]) R0``, translation ``t0 + p[3:]``."""
    R = rotvec_to_matrix(p[:3]) @ T0[:3, :3]
    return make_transform(R, T0[:3, 3] + p[3:6])


def mean_pose(Ts: np.ndarray) -> np.ndarray:
    """Chordal mean of rigid transforms (K, 4, 4): projected mean rotation, mean translation."""
    Ts = np.asarray(Ts, dtype=float)
    return make_transform(project_to_so3(Ts[:, :3, :3].mean(axis=0)), Ts[:, :3, 3].mean(axis=0))
