"""Small SE(3) helpers for the calibrations: Kabsch fit, axis-angle rotations, pose averaging."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from ..transforms import kabsch, make_transform, project_to_so3  # noqa: F401  (kabsch re-exported)

__all__ = ["kabsch", "axis_angle_matrices", "rotvec_to_matrix", "matrix_to_rotvec", "mean_pose",
           "invert", "perturb"]


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation vector(s) (..., 3) in radians to matrices (..., 3, 3)."""
    return Rotation.from_rotvec(np.asarray(v, dtype=float)).as_matrix()


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix/matrices (..., 3, 3) to rotation vector(s) (..., 3) in radians."""
    return Rotation.from_matrix(np.asarray(R, dtype=float)[..., :3, :3]).as_rotvec()


def axis_angle_matrices(axis: np.ndarray, angles_rad: np.ndarray) -> np.ndarray:
    """Rotations about one unit ``axis`` (3,) by each angle (K,) (right-hand), shape (K, 3, 3)."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    th = np.asarray(angles_rad, dtype=float)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3) + s * Kx + (1 - c) * (Kx @ Kx)


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (or a stack (..., 4, 4))."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    Ri = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Ri
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Ri, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def perturb(T0: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``T0`` left-multiplied by the small motion ``p = (rotvec (3), translation (3))``:
    rotation ``exp(p[:3]) R0``, translation ``t0 + p[3:]``."""
    R = rotvec_to_matrix(p[:3]) @ T0[:3, :3]
    return make_transform(R, T0[:3, 3] + p[3:6])


def mean_pose(Ts: np.ndarray) -> np.ndarray:
    """Chordal mean of rigid transforms (K, 4, 4): projected mean rotation, mean translation."""
    Ts = np.asarray(Ts, dtype=float)
    return make_transform(project_to_so3(Ts[:, :3, :3].mean(axis=0)), Ts[:, :3, 3].mean(axis=0))
