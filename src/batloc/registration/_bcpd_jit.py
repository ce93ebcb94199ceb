"""numba kernels of BCPD (private), in their own module so that numba loads only when a
problem is big enough to need them (importing numba and loading the first cached kernel
costs ~0.4 s, more than a small registration takes)."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def sqdist_jit(A, B):  # pragma: no cover
    n, D = A.shape
    m = B.shape[0]
    out = np.empty((n, m))
    for i in range(n):
        for j in range(m):
            s = 0.0
            for d in range(D):
                t = A[i, d] - B[j, d]
                s += t * t
            out[i, j] = s
    return out


@njit(cache=True, nogil=True)
def neighbour_estep(X, Yh, idx, logc, lout, inv2s, r2, nx, ny, inv_tau, use_normals):  # pragma: no cover
    """Numba kernel of :func:`estep_kdtree` (one pass over the N x k neighbour lists)."""
    N, K = idx.shape
    M, D = Yh.shape
    nu = np.zeros(M)
    PX = np.zeros((M, D))
    nup = np.zeros(N)
    L = np.empty(K)
    for n in range(N):
        a = lout
        for j in range(K):
            m = idx[n, j]
            L[j] = -np.inf
            if m >= M:
                continue
            d2 = 0.0
            for d in range(D):
                t = Yh[m, d] - X[n, d]
                d2 += t * t
            if d2 > r2:
                continue
            v = logc[m] - d2 * inv2s
            if use_normals:
                dot = 0.0
                for d in range(D):
                    dot += ny[m, d] * nx[n, d]
                v += (abs(dot) - 1.0) * inv_tau
            L[j] = v
            if v > a:
                a = v
        if a == -np.inf:
            continue
        den = np.exp(lout - a)
        for j in range(K):
            if L[j] > -np.inf:
                L[j] = np.exp(L[j] - a)
                den += L[j]
            else:
                L[j] = 0.0
        tot = 0.0
        for j in range(K):
            if L[j] > 0.0:
                p = L[j] / den
                m = idx[n, j]
                nu[m] += p
                for d in range(D):
                    PX[m, d] += p * X[n, d]
                tot += p
        nup[n] = tot
    return nu, nup, PX




@njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def weighted_gram_apply(Q, nu, xT, lo, hi):  # pragma: no cover
    """``(Q[lo:hi]^T (nu[lo:hi] * (Q[lo:hi] @ xT.T))).T`` (D, r) in one pass over the rows of ``Q``
    (M, r), ``xT`` (D, r): the two products of a conjugate-gradient step read ``Q`` once instead of
    twice (they are bound by memory, not arithmetic). The row sums are reassociated (SIMD), so
    they differ from BLAS' by rounding; the result depends only on the inputs and ``lo, hi``."""
    r = Q.shape[1]
    D = xT.shape[0]
    out = np.zeros((D, r))
    for m in range(lo, hi):
        w = nu[m]
        if w == 0.0:
            continue
        for d in range(D):
            t = 0.0
            for j in range(r):
                t += Q[m, j] * xT[d, j]
            t *= w
            for j in range(r):
                out[d, j] += Q[m, j] * t
    return out
