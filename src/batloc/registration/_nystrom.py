"""Low-rank eigen-bases of the BCPD kernel matrix G (private).

A :class:`KernelBasis` represents ``G ~= Q diag(lam) Q^T`` by a feature map
``Q(p) = k(p, B) @ W`` over basis points ``B``, so that the same map also extends the
displacement field to new points (BCPD++'s Gaussian-process interpolation):

- exact (dense): ``B = Y``, ``W = U / lam`` from the eigendecomposition of the full G,
  keeping the eigenvalues above ``rel_tol * lam_max`` (the rest are numerical noise);
- Nystrom (``K`` random samples ``Z`` of Y): ``G ~= G_YZ G_ZZ^-1 G_ZY``; with
  ``G_ZZ = U L U^T``, ``W = sqrt(K/M) U / L`` and ``lam = (M/K) L``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._threads import MIN_PARALLEL_WORK, blas_one_thread, map_ranges
from ._kernels import kernel_diag, kernel_matrix

#: up to this many points the small dense linear algebra of BCPD stays in numpy: importing
#: scipy.linalg costs ~0.3 s per process, more than a registration of that size takes
NUMPY_LINALG_MAX = 256


@dataclass(frozen=True)
class KernelBasis:
    """``G ~= Q diag(lam) Q^T`` with ``Q(p) = k(p, points) @ W``.

    Attributes
    ----------
    points : ndarray, shape (b, D)   basis points (normalised source units)
    W : ndarray, shape (b, r)
    lam : ndarray, shape (r,)        eigenvalues (> 0)
    kind, beta : the kernel
    """

    points: np.ndarray
    W: np.ndarray
    lam: np.ndarray
    kind: str
    beta: float

    @property
    def rank(self) -> int:
        return len(self.lam)

    @property
    def k0(self) -> float:
        return kernel_diag(self.beta, self.kind)

    def features(self, P: np.ndarray, chunk: int = 1_000_000) -> np.ndarray:
        """``Q(P)``, shape (len(P), r); computed in blocks of ``chunk`` kernel entries, the rows
        cut into fixed ranges over all cores (each row's value does not depend on the cut)."""
        return self.kernel_times(P, self.W, chunk)

    def kernel_times(self, P: np.ndarray, C: np.ndarray, chunk: int = 1_000_000) -> np.ndarray:
        """``k(P, points) @ C`` (len(P), C.shape[1]) for ``C`` (b, c), in blocks as :meth:`features`.

        ``features(P) @ w`` is ``kernel_times(P, W @ w)``: for the displacement field's mean
        (``c = D``), ``O(len(P) b D)`` instead of the ``O(len(P) b r)`` of the features."""
        P = np.asarray(P, dtype=float)
        C = np.asarray(C, dtype=float)
        out = np.empty((len(P), C.shape[1]))
        step = max(1, chunk // max(1, len(self.points)))

        def part(lo, hi):
            for i in range(lo, hi, step):
                j = min(i + step, hi)
                out[i:j] = kernel_matrix(P[i:j], self.points, self.beta, self.kind) @ C

        work = len(P) * len(self.points)
        if work < MIN_PARALLEL_WORK:
            part(0, len(P))
        else:
            with blas_one_thread():
                map_ranges(part, len(P), work, None)
        return out


def exact_basis(Y: np.ndarray, kind: str, beta: float, rel_tol: float = 1e-12
                ) -> tuple[KernelBasis, np.ndarray]:
    """Eigendecomposition of the full kernel matrix of ``Y`` (M, D).

    Returns the basis and ``Q`` (M, r), the eigenvectors themselves.
    O(M^2) memory and O(M^3) time: meant for M up to a few thousand.
    """
    G = kernel_matrix(Y, Y, beta, kind)
    lam_max_bound = float(np.max(np.abs(G).sum(axis=1)))  # Gershgorin bound on lam_max
    # the whole spectrum by MRRR (dsyevr): as fast as asking for the eigenvalues above a bound
    # when few are kept, and ~3x faster when many are (imq), since a value range switches
    # LAPACK to bisection and inverse iteration
    if len(Y) <= NUMPY_LINALG_MAX:
        lam, U = np.linalg.eigh(G)
    else:
        import scipy.linalg

        lam, U = scipy.linalg.eigh(G, driver="evr", overwrite_a=True, check_finite=False)
    keep = lam > rel_tol * lam_max_bound
    keep &= lam > rel_tol * (lam.max() if len(lam) else 1.0)
    lam, U = lam[keep], U[:, keep]
    return KernelBasis(Y, U / lam, lam, kind, beta), U


def nystrom_basis(Y: np.ndarray, kind: str, beta: float, n_samples: int,
                  rng: np.random.Generator, rel_tol: float = 1e-10) -> tuple[KernelBasis, np.ndarray]:
    """Nystrom approximation of the kernel matrix of ``Y`` (M, D) from ``n_samples`` rows.

    Returns the basis and ``Q = Q(Y)`` (M, r). O(M K) memory, O(M K^2) time.
    """
    M = len(Y)
    K = min(int(n_samples), M)
    idx = np.sort(rng.choice(M, size=K, replace=False))
    Z = Y[idx]
    L, U = np.linalg.eigh(kernel_matrix(Z, Z, beta, kind))
    keep = L > rel_tol * L.max()
    L, U = L[keep], U[:, keep]
    basis = KernelBasis(Z, np.sqrt(K / M) * U / L, (M / K) * L, kind, beta)
    return basis, basis.features(Y)
