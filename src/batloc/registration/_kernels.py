"""Motion-coherence kernels of BCPD (private).

The kernel ``k(y, y')`` of the displacement prior, as the reference program defines them
(``r = |y - y'|``, ``beta`` the kernel width, in normalised units):

- ``gauss``: ``exp(-r^2 / (2 beta^2))``
- ``imq`` (inverse multiquadric): ``(r^2 + beta^2)^(-1/2)``
- ``rq`` (rational quadratic): ``beta^2 / (r^2 + beta^2)`` (= ``1 - r^2 / (r^2 + beta^2)``)
"""
from __future__ import annotations

import numpy as np

KERNELS = ("gauss", "imq", "rq")

#: below this many pairs ``sqdist`` stays in numpy: loading numba costs ~0.4 s per process
#: (import and the first cached kernel), far more than small problems take
NUMPY_MAX_PAIRS = 40_000


def sqdist(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances, shape (len(A), len(B)).

    Computed from the differences (exact to rounding, unlike |a|^2 + |b|^2 - 2 a.b), in a
    numba loop: for D = 2 or 3 that is ~3x faster than the GEMM form (numpy, one coordinate at
    a time, for fewer than ``NUMPY_MAX_PAIRS`` pairs, where numba's start-up would dominate).
    """
    if len(A) * len(B) <= NUMPY_MAX_PAIRS:
        # one coordinate at a time: a reduction over a last axis of length D is ~10x slower
        # than D whole-array adds, and an (n, m, D) temporary is not needed (the same sums, in
        # the same order, for D <= 8)
        A = np.asarray(A, dtype=np.float64)
        B = np.asarray(B, dtype=np.float64)
        out = np.subtract.outer(A[:, 0], B[:, 0])
        out *= out
        for d in range(1, A.shape[1]):
            t = np.subtract.outer(A[:, d], B[:, d])
            t *= t
            out += t
        return out
    from ._bcpd_jit import sqdist_jit

    return sqdist_jit(np.ascontiguousarray(A, dtype=np.float64), np.ascontiguousarray(B, dtype=np.float64))


def kernel_from_sqdist(d2: np.ndarray, beta: float, kind: str) -> np.ndarray:
    """Apply the kernel to squared distances (in place where possible)."""
    b2 = beta * beta
    if kind == "gauss":
        d2 *= -0.5 / b2
        return np.exp(d2, out=d2)
    if kind == "imq":
        d2 += b2
        np.sqrt(d2, out=d2)
        return np.divide(1.0, d2, out=d2)
    if kind == "rq":
        d2 += b2
        return np.divide(b2, d2, out=d2)
    raise ValueError(f"unknown kernel {kind!r}; use one of {KERNELS}")


def gauss_matrix(A: np.ndarray, B: np.ndarray, scale: float, out: np.ndarray | None = None) -> np.ndarray:
    """``exp(scale * |A_i - B_j|^2)`` (``scale <= 0``), shape (len(A), len(B)), into ``out`` if given
    (C-contiguous).

    Above ``NUMPY_MAX_PAIRS`` pairs in one numba pass (distances as :func:`sqdist`, its
    vectorised ``exp`` within 1-2 ulp of numpy's: ``_bcpd_jit``), about 3x faster than
    ``np.exp(scale * sqdist(A, B))``."""
    if len(A) * len(B) <= NUMPY_MAX_PAIRS:
        d2 = sqdist(A, B)
        d2 *= scale
        return np.exp(d2, out=d2 if out is None else out)
    from ._bcpd_jit import gauss_rows

    out = np.empty((len(A), len(B))) if out is None else out
    return gauss_rows(np.ascontiguousarray(A, dtype=np.float64), np.ascontiguousarray(np.asarray(B, np.float64).T),
                      float(scale), out)


def kernel_matrix(A: np.ndarray, B: np.ndarray, beta: float, kind: str) -> np.ndarray:
    """Kernel matrix ``k(A_i, B_j)``, shape (len(A), len(B))."""
    if kind == "gauss":
        return gauss_matrix(A, B, -0.5 / (beta * beta))
    return kernel_from_sqdist(sqdist(A, B), beta, kind)


def kernel_diag(beta: float, kind: str) -> float:
    """``k(y, y)`` (the prior variance factor of one displacement)."""
    if kind == "imq":
        return 1.0 / beta
    if kind in ("gauss", "rq"):
        return 1.0
    raise ValueError(f"unknown kernel {kind!r}; use one of {KERNELS}")
