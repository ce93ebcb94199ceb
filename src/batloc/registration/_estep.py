"""BCPD's E-step: the matching probabilities P (M x N) reduced to what the M-step needs (private).

Every variant returns an :class:`EStats` with

- ``nu``   (M,)   ``sum_n p_mn``
- ``nup``  (N,)   ``sum_m p_mn``
- ``PX``   (M, D) ``sum_n p_mn x_n``

where ``p_mn = (1-w) a_m phi_mn / (w / V + (1-w) sum_m' a_m' phi_m'n)`` and
``phi_mn = N(x_n; y_m, sigma^2 I)``. P itself is never stored whole: the dense variant works
in column blocks (O(M * block) memory), the KD-tree variant keeps ``k`` neighbours per target
point (O(N k)), the Nystrom variant uses ``J`` landmark points (O((M + N) J)).
The dense and KD-tree variants work in the log domain per column, so nothing underflows
when sigma is small. The KD-tree variant is a numba kernel (``_bcpd_jit``, loaded on first use); the dense one stays in
numpy, whose vectorised ``exp`` is faster than a scalar loop.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from ._kernels import sqdist


@dataclass(frozen=True)
class EStats:
    nu: np.ndarray
    nup: np.ndarray
    PX: np.ndarray


def _log_terms(alpha: np.ndarray, sigma2: float, omega: float, vol: float, D: int):
    """log((1-w) a_m (2 pi s2)^(-D/2)) per m, and log(w / V) (or -inf)."""
    logc = np.log1p(-omega) + np.log(alpha) - 0.5 * D * np.log(2.0 * np.pi * sigma2)
    lout = np.log(omega / vol) if omega > 0 else -np.inf
    return logc, lout


def _normal_args(normals, D: int):
    if normals is None:
        z = np.zeros((1, D))
        return z, z, 0.0, False
    nx, ny, tau = normals
    return np.ascontiguousarray(nx), np.ascontiguousarray(ny), 1.0 / tau, True


def estep_dense(X: np.ndarray, Yh: np.ndarray, sigma2: float, alpha: np.ndarray, omega: float,
                vol: float, block_entries: int = 2_000_000, normals=None) -> EStats:
    """Exact E-step, O(M N D) time, O(M * block) memory.

    ``normals``: optional ``(nx (N, 3), ny (M, 3), tau)``; multiplies ``phi_mn`` by the axial
    normal-agreement factor ``exp((|nx_n . ny_m| - 1) / tau)``.
    """
    N, D = X.shape
    M = len(Yh)
    logc, lout = _log_terms(alpha, sigma2, omega, vol, D)
    nu = np.zeros(M)
    PX = np.zeros((M, D))
    nup = np.empty(N)
    step = max(1, block_entries // M)
    inv2s = -0.5 / sigma2
    for i in range(0, N, step):
        Xb = X[i:i + step]
        L = sqdist(Yh, Xb)
        L *= inv2s
        L += logc[:, None]
        if normals is not None:
            nx, ny, tau = normals
            L += (np.abs(ny @ nx[i:i + step].T) - 1.0) / tau
        a = L.max(axis=0)
        np.maximum(a, lout, out=a)
        L -= a[None, :]
        np.exp(L, out=L)
        den = L.sum(axis=0)
        if omega > 0:
            den += np.exp(lout - a)
        L /= den[None, :]
        nu += L.sum(axis=1)
        PX += L @ Xb
        nup[i:i + step] = L.sum(axis=0)
    return EStats(nu, nup, PX)


def knn(X: np.ndarray, Yh: np.ndarray, k: int, radius: float, workers: int = 1) -> np.ndarray:
    """Indices (N, k) of the ``k`` nearest points of ``Yh`` to each ``X`` within ``radius``
    (``len(Yh)`` where fewer are found)."""
    from scipy.spatial import cKDTree

    k = min(k, len(Yh))
    _, idx = cKDTree(Yh).query(X, k=k, distance_upper_bound=radius, workers=workers)
    return idx[:, None] if k == 1 else idx


def estep_kdtree(X: np.ndarray, Yh: np.ndarray, sigma2: float, alpha: np.ndarray, omega: float,
                 vol: float, k: int, radius: float, workers: int = 1, normals=None,
                 idx: np.ndarray | None = None) -> EStats:
    """E-step over the ``k`` nearest source points of each target point within ``radius``.

    O(N k) time and memory; the terms left out are those of farther points (Gaussian tails).
    ``idx``: neighbour lists from :func:`knn` to reuse (distances are recomputed exactly
    from the current ``Yh``, and the ``radius`` cut applied again). ``normals`` as in
    :func:`estep_dense`.
    """
    D = X.shape[1]
    logc, lout = _log_terms(alpha, sigma2, omega, vol, D)
    if idx is None:
        idx = knn(X, Yh, k, radius, workers)
    nx, ny, inv_tau, use = _normal_args(normals, D)
    from ._bcpd_jit import neighbour_estep

    nu, nup, PX = neighbour_estep(np.ascontiguousarray(X), np.ascontiguousarray(Yh),
                                   np.ascontiguousarray(idx, dtype=np.int64), logc, float(lout),
                                   0.5 / sigma2, radius * radius, nx, ny, inv_tau, use)
    return EStats(nu, nup, PX)


def estep_nystrom(X: np.ndarray, Yh: np.ndarray, sigma2: float, alpha: np.ndarray, omega: float,
                  vol: float, n_samples: int, rng: np.random.Generator) -> EStats:
    """E-step with a Nystrom approximation of the Gaussian affinity ``exp(-|x - y|^2 / 2 s2)``.

    ``J = n_samples`` landmarks are drawn from the union of X and Y each call;
    O((M + N) J) time and memory. Good while sigma is large; poor once it is small
    (use the KD-tree variant there).
    """
    N, D = X.shape
    pool = np.vstack([X, Yh])
    J = min(int(n_samples), len(pool))
    Z = pool[rng.choice(len(pool), size=J, replace=False)]
    inv2s = -0.5 / sigma2
    Kzz = np.exp(sqdist(Z, Z) * inv2s)
    Kzz[np.diag_indices(J)] += 1e-8 * J  # jitter: Kzz is near singular once sigma is small
    cho = scipy.linalg.cho_factor(Kzz, lower=True, check_finite=False)
    Kxz = np.exp(sqdist(X, Z) * inv2s)   # (N, J)
    Kyz = np.exp(sqdist(Yh, Z) * inv2s)  # (M, J)
    norm = (2.0 * np.pi * sigma2) ** (-0.5 * D)
    # products right to left: O((M + N) J (1 + D) + J^3), never (M + N) J^2
    s_n = np.maximum(Kxz @ scipy.linalg.cho_solve(cho, Kyz.T @ alpha, check_finite=False), 0.0)
    # a target point whose affinity the low-rank form puts at ~0 (far from everything, or lost
    # to the approximation) is dropped rather than given a huge weight 1 / s_n
    s_n[s_n < 1e-10 * max(float(s_n.max()), np.finfo(float).tiny)] = 0.0
    den = (1.0 - omega) * norm * s_n + (omega / vol if omega > 0 else 0.0)
    c_n = np.zeros(N)
    ok = den > 0
    c_n[ok] = (1.0 - omega) * norm / den[ok]
    nup = c_n * s_n
    G = scipy.linalg.cho_solve(cho, Kxz.T @ np.column_stack([c_n, c_n[:, None] * X]), check_finite=False)
    H = (Kyz @ G) * alpha[:, None]                           # (M, 1 + D)
    nu = np.maximum(H[:, 0], 0.0)
    PX = np.where(H[:, :1] > 0, H[:, 1:], 0.0)
    return EStats(nu, nup, PX)
