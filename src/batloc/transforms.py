"""The package's geometry helpers: rigid transforms named by their frames, rotations, unit
vectors and normals, voxel-grid keys. Every module, the simulator included, takes these from
here rather than writing its own.

- Transforms: a 4x4 homogeneous matrix ``T_a_to_b`` maps coordinates in frame a to frame b
  (mm): :func:`apply` (points, or directions with ``rotate_only``), :func:`make_transform`,
  :func:`invert`, :func:`rot_z`, :func:`kabsch`, rigidity checks. A :class:`Transform` carries
  its frames: ``p_target = T.matrix @ p_source``, the contract's ``a_to_b`` is
  ``Transform(matrix, source="a", target="b")``, and composition checks them
  (``T_b_to_c @ T_a_to_b`` gives ``a_to_c``).
- Rotations: :func:`rotation_about` (axis and angle), :func:`rotation_between` (one direction
  onto another), :func:`rotation_angle_deg` / :func:`rotation_error_deg` (the angle between
  two), :func:`project_to_so3`.
- Directions: :func:`unit` (vectors or rows normalised), :func:`unit_vector` (a checked input
  direction), :func:`orient` (normals signed to agree with given directions),
  :func:`pca_normals` (sign-free normals of a sampled surface).
- Grids: :func:`grid_keys` (one integer key per cell of a voxel or pixel grid).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import InputError

__all__ = [
    "Transform",
    "kabsch",
    "rot_z",
    "rotation_about",
    "rotation_between",
    "rotation_angle_deg",
    "rotation_error_deg",
    "translation_error",
    "is_rigid",
    "check_rigid",
    "project_to_so3",
    "make_transform",
    "invert",
    "apply",
    "unit",
    "unit_vector",
    "orthonormal_rows",
    "orient",
    "pca_normals",
    "grid_keys",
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


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (or of a stack (..., 4, 4)): ``T_b_to_a`` from ``T_a_to_b``.

    Examples
    --------
    >>> T = make_transform(rot_z(30.0)[:3, :3], [10.0, 0.0, 600.0])
    >>> bool(np.allclose(invert(T) @ T, np.eye(4)))
    True
    """
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    Ri = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Ri
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Ri, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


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


def rotation_about(axis, angle_rad) -> np.ndarray:
    """Rotation about ``axis`` by ``angle_rad`` radians (right-hand rule, Rodrigues' formula).

    Parameters
    ----------
    axis : array_like, shape (3,)
        Any non-zero length (normalised here).
    angle_rad : float or array_like, shape (K,)

    Returns
    -------
    ndarray, shape (3, 3), or (K, 3, 3) for K angles

    Examples
    --------
    >>> np.round(rotation_about([0.0, 0.0, 2.0], np.pi / 2), 12) + 0.0
    array([[ 0., -1.,  0.],
           [ 1.,  0.,  0.],
           [ 0.,  0.,  1.]])
    """
    k = unit(axis)
    th = np.asarray(angle_rad, dtype=float)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    if th.ndim == 0:
        return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3) + s * Kx + (1 - c) * Kx @ Kx


def rotation_between(a, b) -> np.ndarray:
    """Smallest rotation (3, 3) taking direction ``a`` onto direction ``b`` (any non-zero lengths).

    Examples
    --------
    >>> np.round(rotation_between([1.0, 0.0, 0.0], [0.0, 3.0, 0.0]) @ [1.0, 0.0, 0.0], 12) + 0.0
    array([0., 1., 0.])
    """
    a = unit(a)
    b = unit(b)
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        p = np.eye(3)[np.argmin(np.abs(a))]
        return rotation_about(np.cross(a, p), np.pi)
    return rotation_about(v / s, np.arctan2(s, c))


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


def unit(v, eps: float = 1e-12) -> np.ndarray:
    """``v`` divided by its length: a vector (3,), or every row (last axis) of an array.

    A length below ``eps`` divides by ``eps`` instead (a zero row stays zero, no NaN).

    Examples
    --------
    >>> unit([0.0, 3.0, 4.0])
    array([0. , 0.6, 0.8])
    >>> unit(np.array([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]))
    array([[1., 0., 0.],
           [0., 0., 0.]])
    """
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v) if v.ndim == 1 else np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, eps)


def orthonormal_rows(axes) -> np.ndarray:
    """Orthonormal rows spanning the directions ``axes`` ((3,) or (k, 3)), in their order
    (Gram-Schmidt; a row within 1e-6 of the span of those before it is dropped): shape (m, 3).

    Examples
    --------
    >>> orthonormal_rows([[0.0, 0.0, 2.0], [1.0, 0.0, 1.0]])
    array([[0., 0., 1.],
           [1., 0., 0.]])
    """
    out: list = []
    for a in np.atleast_2d(np.asarray(axes, float)):
        for b in out:
            a = a - (a @ b) * b
        if np.linalg.norm(a) > 1e-6:
            out.append(a / np.linalg.norm(a))
    return np.array(out).reshape(-1, 3)


def unit_vector(v, what: str) -> np.ndarray:
    """``v`` as a unit 3-vector; :class:`InputError` naming ``what`` when it is not one (an input
    direction such as ``reference_up``)."""
    a = np.asarray(v, dtype=float).reshape(-1)
    n = float(np.linalg.norm(a)) if a.size == 3 else 0.0
    if a.size != 3 or not np.isfinite(n) or n < 1e-9:
        raise InputError(None, f"{what} must be a non-zero 3-vector, got {v!r}")
    return a / n


def orient(normals: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """``normals`` (N, 3), each row's sign flipped where it points away from ``toward`` (N, 3) or (3,)
    (negative dot product); a new array.

    Examples
    --------
    >>> orient(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, 5.0], [0.0, 1.0, -1.0]]))
    array([[ 0.,  0.,  1.],
           [-0., -0., -1.]])
    """
    N = np.asarray(normals, dtype=float)
    toward = np.broadcast_to(np.asarray(toward, dtype=float), N.shape)
    return np.where((np.einsum("ij,ij->i", N, toward) < 0)[:, None], -N, N)


def pca_normals(query: np.ndarray, cloud: np.ndarray, tree=None, k: int = 10) -> np.ndarray:
    """Unit normals (n, 3) at the points ``query`` (n, 3) of a sampled surface ``cloud`` (M, 3):
    the smallest principal axis of each query point's ``k`` nearest cloud points (sign free).

    ``tree`` is a ``scipy.spatial.cKDTree`` of ``cloud`` where the caller has one.
    """
    cloud = np.asarray(cloud, dtype=float)
    if tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(cloud)
    _, idx = tree.query(query, k=min(k, len(cloud)))
    nb = cloud[idx] - cloud[idx].mean(axis=1, keepdims=True)
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vec[:, :, 0]


def grid_keys(cells: np.ndarray, pad: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One integer key per cell of a grid in D dimensions (voxels, image bins).

    Parameters
    ----------
    cells : ndarray of int, shape (N, D)
        Each point's cell coordinates (``floor(p / size)``: where the grid is anchored is the
        caller's choice).
    pad : int
        Empty cells kept below and above the occupied ones in every dimension (so that a
        neighbour's coordinate ``-1`` or ``+1`` still has a key).

    Returns
    -------
    cells : ndarray of int64, shape (N, D)
        The coordinates shifted so that the lowest occupied cell is at ``pad``.
    keys : ndarray of int64, shape (N,)
        ``(c0 * dims[1] + c1) * dims[2] + c2`` (row-major); equal keys, same cell.
    dims : ndarray of int64, shape (D,)
        The grid's size in cells (occupied extent plus ``2 * pad``).

    Examples
    --------
    >>> c, keys, dims = grid_keys(np.floor(np.array([[0.5, 0.5], [1.5, 0.2], [0.7, 0.9]]) / 1.0).astype(int))
    >>> keys.tolist(), dims.tolist()
    ([0, 1, 0], [2, 1])
    """
    c = np.asarray(cells, dtype=np.int64)
    c = c - c.min(axis=0) + pad
    dims = c.max(axis=0) + 1 + pad
    keys = c[:, 0]
    for d in range(1, c.shape[1]):
        keys = keys * dims[d] + c[:, d]
    return c, keys, dims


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
        return Transform(invert(self.matrix), self.target, self.source)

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
        return apply(self.matrix, vectors, rotate_only=True)

    def error_to(self, other: Transform) -> tuple[float, float]:
        """(rotation error in degrees, translation error in mm) against ``other``."""
        return rotation_error_deg(self.R, other.R), translation_error(self.matrix, other.matrix)

    def tolist(self) -> list[list[float]]:
        return self.matrix.tolist()
