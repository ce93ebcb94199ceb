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
when sigma is small. The KD-tree variant is a numba kernel (``_bcpd_jit``, loaded on first use);
so is the dense one above ``_kernels.NUMPY_MAX_PAIRS`` pairs (one column of P at a time, with
``_bcpd_jit``'s vectorised ``exp``); below, the dense one stays in numpy (no numba start-up).

Both cores (or ``workers`` threads): the target points are cut into fixed row ranges, each
reduced by one thread of :mod:`batloc._threads`' pool, and the partial sums are added in range
order, so the result is the same bit for bit whatever ``workers`` is.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._threads import map_ranges, n_workers
from ._kernels import NUMPY_MAX_PAIRS, gauss_matrix, sqdist

__all__ = ["EStats", "estep_dense", "estep_kdtree", "estep_nystrom", "gauss_affinity", "knn"]


@dataclass(frozen=True)
class EStats:
    """``nu`` (M,), ``nup`` (N,), ``PX`` (M, D); ``pxx`` (M,) ``sum_n p_mn |x_n|^2`` where the
    E-step gives it consistently with ``nu`` and ``PX`` (Nystrom), else None (use ``nup @ |x|^2``)."""

    nu: np.ndarray
    nup: np.ndarray
    PX: np.ndarray
    pxx: np.ndarray | None = None


def gauss_affinity(A: np.ndarray, B: np.ndarray, sigma2: float, workers: int | None = None) -> np.ndarray:
    """``exp(-|a_i - b_j|^2 / (2 sigma2))``, shape (len(A), len(B)), rows computed in parallel."""
    out = np.empty((len(A), len(B)))
    inv2s = -0.5 / sigma2

    def part(lo, hi):
        gauss_matrix(A[lo:hi], B, inv2s, out=out[lo:hi])

    map_ranges(part, len(A), len(A) * len(B), workers)
    return out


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
                vol: float, block_entries: int = 200_000, normals=None, workers: int | None = None
                ) -> EStats:
    """Exact E-step, O(M N D) time, O(block_entries) memory per thread (O(M D) above
    ``NUMPY_MAX_PAIRS`` pairs).

    Above ``NUMPY_MAX_PAIRS`` pairs by a numba kernel that takes one column of P at a time
    (distances, log-sum-exp, the vectorised ``exp`` of ``_bcpd_jit`` and the sums in one
    pass each over ``M`` values in cache): about 5x faster than numpy on 2000 x 2000. Below,
    in numpy (no numba start-up), ``block_entries``: columns are taken ``block_entries // M``
    at a time; the default (1.6 MB of doubles) keeps each block in a core's cache through the
    ~10 passes over it.

    ``normals``: optional ``(nx (N, 3), ny (M, 3), tau)``; multiplies ``phi_mn`` by the axial
    normal-agreement factor ``exp((|nx_n . ny_m| - 1) / tau)``. ``workers``: threads (None: all
    cores); the result does not depend on it.
    """
    N, D = X.shape
    M = len(Yh)
    logc, lout = _log_terms(alpha, sigma2, omega, vol, D)
    nup = np.empty(N)
    inv2s = -0.5 / sigma2
    if M * N > NUMPY_MAX_PAIRS:
        return _estep_dense_jit(X, Yh, logc, lout, inv2s, normals, nup, workers)
    step = max(1, block_entries // M)

    def part(lo, hi):
        nu = np.zeros(M)
        PX = np.zeros((M, D))
        for i in range(lo, hi, step):
            j = min(i + step, hi)
            Xb = X[i:j]
            L = sqdist(Yh, Xb)
            L *= inv2s
            L += logc[:, None]
            if normals is not None:
                nx, ny, tau = normals
                L += (np.abs(ny @ nx[i:j].T) - 1.0) / tau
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
            nup[i:j] = L.sum(axis=0)
        return nu, PX

    parts = map_ranges(part, N, M * N, workers)
    nu, PX = parts[0]
    for a, b in parts[1:]:
        nu += a
        PX += b
    return EStats(nu, nup, PX)


def _estep_dense_jit(X, Yh, logc, lout, inv2s, normals, nup, workers) -> EStats:
    """:func:`estep_dense` by the numba kernel (``_bcpd_jit.dense_estep``) over fixed row ranges."""
    from ._bcpd_jit import dense_estep

    N, D = X.shape
    X = np.ascontiguousarray(X, dtype=np.float64)
    YT = np.ascontiguousarray(Yh.T, dtype=np.float64)
    logc = np.ascontiguousarray(logc, dtype=np.float64)
    if normals is None:
        nx, nyT, inv_tau, use = np.zeros((1, D)), np.zeros((D, 1)), 0.0, False
    else:
        nx, ny, tau = normals
        nx, nyT, inv_tau, use = np.ascontiguousarray(nx), np.ascontiguousarray(ny.T), 1.0 / tau, True

    def part(lo, hi):
        return dense_estep(X, YT, logc, float(lout), float(inv2s), nx, nyT, inv_tau, use, lo, hi, nup)

    parts = map_ranges(part, N, N * len(Yh), workers)
    nu, PXT = parts[0]
    for a, b in parts[1:]:
        nu += a
        PXT += b
    return EStats(nu, nup, np.ascontiguousarray(PXT.T))


def knn(X: np.ndarray, Yh: np.ndarray, k: int, radius: float, workers: int = 1) -> np.ndarray:
    """Indices (N, k) of the ``k`` nearest points of ``Yh`` to each ``X`` within ``radius``
    (``len(Yh)`` where fewer are found), nearest first.

    In 3-D by the grid search of :mod:`._gridknn` (exact, ~1.5x faster than the KD-tree for
    ``k = 24`` on the fine stage's surfaces), else by ``scipy.spatial.cKDTree``."""
    k = min(k, len(Yh))
    if X.shape[1] == 3 and len(Yh) > 0:
        from ._gridknn import Grid, grid_knn

        return grid_knn(Grid.build(Yh), X, k, radius, lambda fn, n, work: map_ranges(fn, n, work, workers))
    from scipy.spatial import cKDTree

    _, idx = cKDTree(Yh).query(X, k=k, distance_upper_bound=radius, workers=workers)
    return idx[:, None] if k == 1 else idx


def estep_kdtree(X: np.ndarray, Yh: np.ndarray, sigma2: float, alpha: np.ndarray, omega: float,
                 vol: float, k: int, radius: float, workers: int | None = None, normals=None,
                 idx: np.ndarray | None = None) -> EStats:
    """E-step over the ``k`` nearest source points of each target point within ``radius``.

    O(N k) time and memory; the terms left out are those of farther points (Gaussian tails).
    ``idx``: neighbour lists from :func:`knn` to reuse (distances are recomputed exactly
    from the current ``Yh``, and the ``radius`` cut applied again). ``normals`` as in
    :func:`estep_dense`; ``workers`` threads (None: all cores), the result does not depend on it.
    """
    from ._bcpd_jit import neighbour_estep

    D = X.shape[1]
    logc, lout = _log_terms(alpha, sigma2, omega, vol, D)
    if idx is None:
        idx = knn(X, Yh, k, radius, n_workers(workers))
    nx, ny, inv_tau, use = _normal_args(normals, D)
    X = np.ascontiguousarray(X)
    Yh = np.ascontiguousarray(Yh)
    idx = np.ascontiguousarray(idx, dtype=np.int64)
    nup = np.empty(len(X))

    def part(lo, hi):
        nu, nup[lo:hi], PX = neighbour_estep(X[lo:hi], Yh, idx[lo:hi], logc, float(lout), 0.5 / sigma2,
                                             radius * radius, nx[lo:hi] if use else nx, ny, inv_tau, use)
        return nu, PX

    parts = map_ranges(part, len(X), idx.size, workers)
    nu, PX = parts[0]
    for a, b in parts[1:]:
        nu += a
        PX += b
    return EStats(nu, nup, PX)


def estep_nystrom(X: np.ndarray, Yh: np.ndarray, sigma2: float, alpha: np.ndarray, omega: float,
                  vol: float, n_samples: int, rng: np.random.Generator, workers: int | None = None
                  ) -> EStats:
    """E-step with a Nystrom approximation of the Gaussian affinity ``exp(-|x - y|^2 / 2 s2)``.

    ``J = n_samples`` landmarks are drawn from the union of X and Y each call;
    O((M + N) J) time and memory. Good while sigma is large; poor once it is small
    (use the KD-tree variant there). ``pxx`` comes from the same low-rank product as ``nu``
    and ``PX``, so that the sigma^2 update ``sum_m pxx_m - 2 PX_m . y_m + nu_m |y_m|^2`` is one
    approximation of ``sum_mn p_mn |x_n - y_m|^2``, not a difference of two different ones.
    """
    import scipy.linalg

    N, D = X.shape
    pool = np.vstack([X, Yh])
    J = min(int(n_samples), len(pool))
    Z = pool[rng.choice(len(pool), size=J, replace=False)]
    inv2s = -0.5 / sigma2
    Kzz = np.exp(sqdist(Z, Z) * inv2s)
    Kzz[np.diag_indices(J)] += 1e-8 * J  # jitter: Kzz is near singular once sigma is small
    cho = scipy.linalg.cho_factor(Kzz, lower=True, check_finite=False)
    Kxz = gauss_affinity(X, Z, sigma2, workers)   # (N, J)
    Kyz = gauss_affinity(Yh, Z, sigma2, workers)  # (M, J)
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
    rhs = np.column_stack([c_n, c_n[:, None] * X, c_n * np.einsum("ij,ij->i", X, X)])
    G = scipy.linalg.cho_solve(cho, Kxz.T @ rhs, check_finite=False)
    H = (Kyz @ G) * alpha[:, None]                           # (M, 2 + D)
    ok = H[:, :1] > 0
    nu = np.maximum(H[:, 0], 0.0)
    PX = np.where(ok, H[:, 1:1 + D], 0.0)
    pxx = np.where(ok[:, 0], H[:, 1 + D], 0.0)
    return EStats(nu, nup, PX, pxx)
