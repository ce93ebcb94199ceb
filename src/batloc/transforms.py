"""Rigid transforms named by their frames.

A :class:`Transform` maps coordinates in frame ``source`` to frame ``target``:
``p_target = T.matrix @ p_source`` (4x4 homogeneous, mm). The contract's file
name ``a_to_b`` is ``Transform(matrix, source="a", target="b")``.

Composition checks frames: ``T_b_to_c @ T_a_to_b`` gives ``a_to_c``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

__all__ = [
    "Transform",
    "kabsch",
    "rot_z",
    "rotation_angle_deg",
    "rotation_error_deg",
    "translation_error",
    "is_rigid",
    "check_rigid",
    "project_to_so3",
    "make_transform",
    "apply",
]


def make_transform(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a 4x4 homogeneous matrix from a 3x3 rotation ``R`` and a 3-vector ``t`` (mm).

    Examples
    --------
    >>> make_transform(t=[1.0, 2.0, 3.0])[:3, 3]
    array([1., 2., 3.])
    """
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def rot_z(angle_deg: float) -> np.ndarray:
    """4x4 rotation about +z by ``angle_deg`` degrees (right-hand rule).

    Examples
    --------
    >>> np.round(apply(rot_z(90.0), np.array([[1.0, 0.0, 0.0]])), 12) + 0.0
    array([[0., 1., 0.]])
    """
    a = np.deg2rad(angle_deg)
    c, s = np.cos(a), np.sin(a)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def apply(T: np.ndarray, points: np.ndarray, *, rotate_only: bool = False) -> np.ndarray:
    """``p' = R p + t`` for every point: the one point-transform helper of the package.

    Parameters
    ----------
    T : ndarray, shape (4, 4) (or (3, 3) with ``rotate_only``)
        ``T_a_to_b``: maps coordinates in frame a to frame b (mm).
    points : ndarray, shape (..., 3)
        Coordinates in frame a, mm (directions such as normals with ``rotate_only``).
    rotate_only : bool
        Apply only the upper-left 3x3 block (directions, or a camera matrix to project with).

    Returns
    -------
    ndarray, shape (..., 3), float64
        Coordinates in frame b.

    Notes
    -----
    ``np.einsum`` rather than ``P @ R.T``: the latter is a skinny BLAS product whose threads
    contend with other kernels on a busy machine (measured 80 ms instead of 0.5 ms for 200k
    points right after the neighbour kernel); einsum runs single-threaded in numpy's own loop.

    Examples
    --------
    >>> apply(make_transform(t=[0.0, 0.0, 5.0]), np.array([[1.0, 2.0, 3.0]]))
    array([[1., 2., 8.]])
    """
    T = np.asarray(T, dtype=np.float64)
    out = np.einsum("...j,ij->...i", np.asarray(points, dtype=np.float64), T[:3, :3])
    if not rotate_only:
        out += T[:3, 3]
    return out


def rotation_angle_deg(R: np.ndarray) -> float:
    """Geodesic angle of a rotation matrix, in degrees, in [0, 180]."""
    R = np.asarray(R, dtype=float)[:3, :3]
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Angle of ``R_true^T R_est`` in degrees (accepts 3x3 or 4x4)."""
    A = np.asarray(R_est, dtype=float)[:3, :3]
    B = np.asarray(R_true, dtype=float)[:3, :3]
    return rotation_angle_deg(B.T @ A)


def translation_error(T_est: np.ndarray, T_true: np.ndarray) -> float:
    """Euclidean distance between the translation parts of two 4x4 transforms (mm)."""
    return float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_true)[:3, 3]))


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius norm) to a 3x3 matrix, via SVD."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def kabsch(model: np.ndarray, measured: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rigid transform mapping ``model`` onto ``measured``.

    Parameters
    ----------
    model, measured : ndarray, shape (N, 3), mm
        Corresponding points, N >= 3 not collinear.
    weights : ndarray, shape (N,), optional

    Returns
    -------
    ndarray, shape (4, 4)
        ``T`` with ``measured ≈ T @ model`` (model frame -> measured frame).

    Examples
    --------
    >>> P = np.random.default_rng(0).normal(size=(20, 3)) * 50.0
    >>> T_model_to_measured = make_transform(rot_z(30.0)[:3, :3], [10.0, -5.0, 600.0])
    >>> T = kabsch(P, apply(T_model_to_measured, P))
    >>> bool(np.allclose(T, T_model_to_measured))
    True
    """
    P = np.asarray(model, dtype=float)
    Q = np.asarray(measured, dtype=float)
    w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    cp, cq = w @ P, w @ Q
    H = (P - cp).T @ ((Q - cq) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return make_transform(R, cq - R @ cp)


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    """True when ``T`` is a finite 4x4 rigid transform (orthonormal, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return bool(
        np.allclose(R.T @ R, np.eye(3), atol=tol)
        and abs(np.linalg.det(R) - 1.0) < tol
        and np.allclose(T[3], [0, 0, 0, 1], atol=1e-9)
    )


def check_rigid(T, path=None, name: str = "transform") -> np.ndarray:
    """Return ``T`` as a float 4x4 array or raise :class:`InputError` saying why it is not rigid."""
    try:
        A = np.asarray(T, dtype=float)
    except (TypeError, ValueError):
        raise InputError(path, f"{name} is not a 4x4 matrix of numbers") from None
    if A.shape != (4, 4):
        raise InputError(path, f"{name} has shape {A.shape}, expected a 4x4 matrix")
    if not np.all(np.isfinite(A)):
        raise InputError(path, f"{name} contains NaN or inf")
    if not is_rigid(A):
        raise InputError(
            path,
            f"{name} is not a rigid transform (rotation part must be orthonormal with det +1 "
            "and the last row 0 0 0 1)",
        )
    return A


@dataclass(frozen=True)
class Transform:
    """A rigid transform from frame ``source`` to frame ``target``.

    Parameters
    ----------
    matrix : ndarray, shape (4, 4)
        Homogeneous matrix, mm: ``p_target = matrix @ p_source``.
    source, target : str
        Frame names (``reference``, ``camera``, ``object``, ``robot``, ...).

    Examples
    --------
    Composing checks the frames: ``T_b_to_c @ T_a_to_b`` is ``T_a_to_c``.

    >>> T_ref_to_cam = Transform(make_transform(t=[0.0, 0.0, 600.0]), "reference", "camera")
    >>> T_cam_to_robot = Transform(rot_z(90.0), "camera", "robot")
    >>> (T_cam_to_robot @ T_ref_to_cam).name
    'reference_to_robot'
    >>> T_ref_to_cam @ T_cam_to_robot
    Traceback (most recent call last):
    ...
    ValueError: cannot compose reference_to_camera after camera_to_robot: frames 'robot' and 'reference' differ
    """

    matrix: np.ndarray = field(repr=False)
    source: str = "a"
    target: str = "b"

    def __post_init__(self):
        M = np.array(self.matrix, dtype=float)
        if M.shape != (4, 4):
            raise ValueError(f"Transform matrix must be 4x4, got {M.shape}")
        M.setflags(write=False)
        object.__setattr__(self, "matrix", M)

    @classmethod
    def identity(cls, frame: str = "a") -> Transform:
        return cls(np.eye(4), frame, frame)

    @classmethod
    def from_rt(cls, R, t, source="a", target="b") -> Transform:
        return cls(make_transform(R, t), source, target)

    @property
    def name(self) -> str:
        return f"{self.source}_to_{self.target}"

    @property
    def R(self) -> np.ndarray:
        return self.matrix[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.matrix[:3, 3]

    def inverse(self) -> Transform:
        R, t = self.R, self.t
        return Transform(make_transform(R.T, -R.T @ t), self.target, self.source)

    def __matmul__(self, other: Transform) -> Transform:
        if not isinstance(other, Transform):
            return NotImplemented
        if other.target != self.source:
            raise ValueError(
                f"cannot compose {self.name} after {other.name}: frames {other.target!r} "
                f"and {self.source!r} differ"
            )
        return Transform(self.matrix @ other.matrix, other.source, self.target)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map points (N, 3) from ``source`` to ``target``."""
        return apply(self.matrix, points)

    def apply_vectors(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate direction vectors (N, 3) (normals) from ``source`` to ``target``."""
        return np.asarray(vectors, dtype=float) @ self.R.T

    def error_to(self, other: Transform) -> tuple[float, float]:
        """(rotation error in degrees, translation error in mm) against ``other``."""
        return rotation_error_deg(self.R, other.R), translation_error(self.matrix, other.matrix)

    def tolist(self) -> list[list[float]]:
        return self.matrix.tolist()
