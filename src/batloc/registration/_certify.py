"""Optimality certificate of a TLS rotation estimate (TEASER, Sec. VI: dual certificate by DRS).

The TLS rotation problem ``min_{R, theta_k = +-1} sum_k (1 + theta_k)/2 |b_k - R a_k|^2 / beta^2
+ (1 - theta_k)/2 cbar2`` is written with the unit quaternion ``q`` of ``R`` as a QCQP in
``x = [q; theta_1 q; ...; theta_K q]`` (n = K + 1 blocks of 4):

    f(x) = x^T Q x   s.t.   q^T q = 1,   x_k x_k^T = q q^T,   x_i x_j^T symmetric.

For any multiplier ``Lambda`` in the span ``L`` of those constraints (block-diagonal parts
``Lambda_00 = -sum_k S_k``, ``Lambda_kk = S_k``; antisymmetric off-diagonal blocks) and the
estimate's cost ``mu = f(x_est)``, every feasible ``x`` (``|x|^2 = n``) satisfies
``f(x) = mu + x^T M x >= mu + n lambda_min(M)`` with ``M = Q - mu J + Lambda``. Hence the
relative suboptimality of the estimate is at most ``-n lambda_min(M) / mu``, and it is
certified optimal when ``M`` is positive semidefinite. ``Lambda`` is searched by
Douglas-Rachford splitting between the PSD cone and the affine set
``{Q - mu J + Lambda : Lambda in L, M x_est = 0}`` (complementary slackness); the affine
projection has a closed form because ``G G^T`` of the constraint map ``Lambda -> Lambda x_est``
is ``Theta (A (x) C_n) Theta`` with ``A = qq^T + (1/2 + n/4)(I - qq^T)`` and ``C_n`` the
centring matrix.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["Certificate", "certify_rotation", "tls_cost", "rotation_to_quaternion"]


@dataclass(frozen=True)
class Certificate:
    """Optimality certificate of the TLS rotation estimate.

    Attributes
    ----------
    certified : bool
        True when ``suboptimality <= certify_tolerance``: the estimate is (near) globally optimal.
    suboptimality : float
        Relative bound ``(f(R_est) - f*) / f(R_est)`` from the best dual certificate found.
    iterations : int
        Douglas-Rachford iterations run.
    """

    certified: bool
    suboptimality: float
    iterations: int


def _r_hom(q: np.ndarray) -> np.ndarray:
    """Rotation matrix as a homogeneous quadratic in q = (x, y, z, w) (exact for unit q)."""
    x, y, z, w = q
    return np.array([
        [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]])


def _quadratic_forms() -> np.ndarray:
    """E (3, 3, 4, 4) with R(q)_ij = q^T E_ij q."""
    e = np.eye(4)
    E = np.zeros((3, 3, 4, 4))
    for a in range(4):
        E[:, :, a, a] = _r_hom(e[a])
        for b in range(a + 1, 4):
            v = (_r_hom(e[a] + e[b]) - _r_hom(e[a]) - _r_hom(e[b])) / 2
            E[:, :, a, b] = v
            E[:, :, b, a] = v
    return E


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()


def tls_cost(a: np.ndarray, b: np.ndarray, R: np.ndarray, beta: float, cbar2: float = 1.0) -> float:
    """TLS rotation cost ``sum_k min(|b_k - R a_k|^2 / beta^2, cbar2)``."""
    r2 = np.sum((b - a @ R.T) ** 2, axis=1) / beta ** 2
    return float(np.minimum(r2, cbar2).sum())


def _cost_matrix(a, b, beta, cbar2):
    """Blocks of Q: diagonal (n, 4, 4) and the first block row (K, 4, 4) (Q_0k = Q_k0)."""
    E = _quadratic_forms()
    K = len(a)
    P = np.einsum("ki,kj,ijab->kab", b, a, E)                           # b^T R a = q^T P q
    nrm = (np.sum(a * a, 1) + np.sum(b * b, 1))[:, None, None]
    Qbar = (nrm * np.eye(4) - 2 * P) / beta ** 2                         # |b - R a|^2 / beta^2
    A = (Qbar + cbar2 * np.eye(4)) / 2
    B = (Qbar - cbar2 * np.eye(4)) / 2
    diag = np.empty((K + 1, 4, 4))
    diag[0] = A.sum(0) / 2
    diag[1:] = A / 2
    return diag, B / 2


def _assemble(diag, row0) -> np.ndarray:
    n = len(diag)
    Q = np.zeros((4 * n, 4 * n))
    for i in range(n):
        Q[4 * i:4 * i + 4, 4 * i:4 * i + 4] = diag[i]
    for k in range(1, n):
        Q[0:4, 4 * k:4 * k + 4] = row0[k - 1]
        Q[4 * k:4 * k + 4, 0:4] = row0[k - 1].T
    return Q


def _blocks(M: np.ndarray, n: int) -> np.ndarray:
    return M.reshape(n, 4, n, 4).transpose(0, 2, 1, 3)


def _unblocks(B: np.ndarray) -> np.ndarray:
    n = B.shape[0]
    return B.transpose(0, 2, 1, 3).reshape(4 * n, 4 * n)


def _proj_L(D: np.ndarray, n: int) -> np.ndarray:
    """Orthogonal projection (Frobenius) of a symmetric matrix onto the multiplier space L."""
    Bk = _blocks(D, n)
    out = (Bk - Bk.transpose(0, 1, 3, 2)) / 2          # antisymmetric blocks off the diagonal
    d = np.einsum("iiab->iab", Bk)
    T = d.mean(0)
    idx = np.arange(n)
    out[idx, idx] = d - T                               # Lambda_ii = D_ii - mean_j D_jj
    return _unblocks(out)


class _Affine:
    """Projection onto {C + Lambda : Lambda in L, (C + Lambda) x = 0}."""

    def __init__(self, C: np.ndarray, x: np.ndarray, theta: np.ndarray, q: np.ndarray):
        self.C, self.x, self.theta, self.q = C, x, theta, q
        self.n = len(theta)
        P = np.outer(q, q)
        c = 0.5 + self.n / 4.0
        self.Ainv = P + (np.eye(4) - P) / c
        self.h = -(C @ x)

    def _gt(self, u: np.ndarray) -> np.ndarray:
        S = np.outer(u, self.x)
        return _proj_L((S + S.T) / 2, self.n)

    def _ggt_pinv(self, r: np.ndarray) -> np.ndarray:
        w = (r.reshape(self.n, 4) * self.theta[:, None])
        w = w - w.mean(0)                               # C_n
        w = w @ self.Ainv.T
        w = w - w.mean(0)
        return (w * self.theta[:, None]).ravel()

    def __call__(self, Y: np.ndarray) -> np.ndarray:
        L0 = _proj_L(Y - self.C, self.n)
        r = L0 @ self.x - self.h
        return self.C + L0 - self._gt(self._ggt_pinv(r))


def _proj_psd(W: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh((W + W.T) / 2)
    return (V * np.maximum(w, 0)) @ V.T


def _one_blas_thread():
    """Context limiting BLAS to one thread: these matrices are small, and on a shared 2-core
    machine a multi-threaded eigensolver was measured 100x slower (5.7 s vs 0.025 s, 404 x 404)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it BLAS keeps its own threading
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def certify_rotation(a: np.ndarray, b: np.ndarray, R: np.ndarray, beta: float, cbar2: float = 1.0,
                     max_iterations: int = 200, tolerance: float = 1e-3, theta: np.ndarray | None = None):
    """Certify (or bound the suboptimality of) a TLS rotation estimate.

    Parameters
    ----------
    a, b : ndarray, shape (K, 3)
        Rotation measurements (TIMs, scaled) with ``b_k ~ R a_k`` for inliers.
    R : ndarray, shape (3, 3)
        The estimate to certify.
    beta : float
        Inlier bound on ``|b_k - R a_k|`` (data units).
    cbar2 : float
        TLS truncation.
    max_iterations : int
        Douglas-Rachford iterations at most.
    tolerance : float
        Relative suboptimality at or below which to stop and call the estimate certified.
    theta : ndarray of +-1, shape (K,), optional
        Inlier (+1) / outlier (-1) labels; by default those of ``R`` (residual within the bound).

    Returns
    -------
    Certificate
        ``suboptimality`` is the relative bound ``(f(R) - f*) / f(R)`` (>= 0).
    """
    with _one_blas_thread():
        return _certify(a, b, R, beta, cbar2, max_iterations, tolerance, theta)


def _certify(a, b, R, beta, cbar2, max_iterations, tolerance, theta):
    from scipy.linalg import eigh

    a = np.asarray(a, float)
    b = np.asarray(b, float)
    K = len(a)
    n = K + 1
    if theta is None:
        r2 = np.sum((b - a @ R.T) ** 2, axis=1) / beta ** 2
        theta = np.where(r2 <= cbar2, 1.0, -1.0)
    th = np.concatenate([[1.0], np.asarray(theta, float)])
    q = rotation_to_quaternion(R)
    x = (th[:, None] * q[None]).ravel()
    diag, row0 = _cost_matrix(a, b, beta, cbar2)
    Q = _assemble(diag, row0)
    mu = float(x @ Q @ x)
    if mu <= 1e-15:
        return Certificate(True, 0.0, 0)
    J = np.zeros_like(Q)
    J[:4, :4] = np.eye(4)
    C = Q - mu * J
    proj_aff = _Affine(C, x, th, q)
    W = proj_aff(C)
    best = np.inf
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 (the count is reported)
        P = _proj_psd(W)
        A = proj_aff(2 * P - W)
        W = W + (A - P)
        lam = float(eigh((A + A.T) / 2, eigvals_only=True, subset_by_index=[0, 0])[0])
        best = min(best, max(0.0, -n * lam / mu))
        if best <= tolerance:
            break
    return Certificate(bool(best <= tolerance), float(best), int(it))
