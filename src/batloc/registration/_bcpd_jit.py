"""numba kernels of BCPD (private), in their own module so that numba loads only when a
problem is big enough to need them (importing numba and loading the first cached kernel
costs ~0.4 s, more than a small registration takes).

``exp_inplace`` is an ``exp`` for the Gaussian affinities and kernels: numpy's float64 ``exp``
is not vectorised on AVX2 machines (about 5 ns per value here), and BCPD++'s fine stage spends
tens of millions of them per fit (the Nystrom E-step's ``N x J`` and ``M x J`` affinities every
loop, the displacement field at every model point). Written as Cody-Waite range reduction
``x = k ln2 + r`` (``|r| <= ln2 / 2``), a degree-13 Taylor polynomial of ``exp(r)`` and ``2^k``
added to the exponent bits, every step is a plain arithmetic loop that LLVM vectorises: about
2 ns per value, within 2 ulp of numpy's (measured over 1e6 values in [-50, 0]). Arguments below
``EXP_MIN`` give 0 (numpy gives subnormals down to -745: below 1e-307, nothing here tells them
from 0).
"""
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


#: below this, exp_inplace returns 0 (2^k must stay a normal number)
EXP_MIN = -708.0
_MAGIC = 6755399441055744.0  # 1.5 * 2^52: adding it rounds to an integer kept in the low mantissa bits
_MAGIC_BITS = 0x4338000000000000
_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238  # ln 2 to 32 bits: k * _LN2_HI is exact for |k| < 2^20
_LN2_LO = 1.9082149292705877e-10


@njit(cache=True, nogil=True, fastmath={"contract"}, error_model="numpy", boundscheck=False)
def _exp_scratch(a, kb, shift=0.0):  # pragma: no cover
    """``a[:] = exp(a - shift)`` (contiguous 1-D float64, ``a - shift <= 709``) with ``kb`` (at
    least as long) as scratch."""
    n = a.shape[0]
    for i in range(n):
        x = a[i] - shift
        v = max(x, EXP_MIN)
        t = v * _LOG2E + _MAGIC
        kf = t - _MAGIC
        r = (v - kf * _LN2_HI) - kf * _LN2_LO
        p = 1.0 / 6227020800.0
        p = p * r + 1.0 / 479001600.0
        p = p * r + 1.0 / 39916800.0
        p = p * r + 1.0 / 3628800.0
        p = p * r + 1.0 / 362880.0
        p = p * r + 1.0 / 40320.0
        p = p * r + 1.0 / 5040.0
        p = p * r + 1.0 / 720.0
        p = p * r + 1.0 / 120.0
        p = p * r + 1.0 / 24.0
        p = p * r + 1.0 / 6.0
        p = p * r + 0.5
        p = p * r + 1.0
        p = p * r + 1.0
        kb[i] = t
        if x < EXP_MIN:
            p = 0.0
        a[i] = p
    ab = a.view(np.int64)
    kk = kb.view(np.int64)
    for i in range(n):
        if ab[i] != 0:
            ab[i] += (kk[i] - _MAGIC_BITS) << 52
    return a


@njit(cache=True, nogil=True)
def exp_inplace(a):  # pragma: no cover
    """``a[:] = exp(a)`` for a contiguous 1-D float64 array of values <= 709 (module docstring)."""
    return _exp_scratch(a, np.empty(a.shape[0]))


@njit(cache=True, nogil=True, boundscheck=False)
def gauss_rows(A, BT, scale, out):  # pragma: no cover
    """``out[i, j] = exp(scale * |A_i - B_j|^2)`` (``scale <= 0``) with ``BT = B.T`` contiguous
    (D, len(B)), row by row (the inner loops run along a row, so they vectorise); ``out``
    C-contiguous (len(A), len(B))."""
    n, D = A.shape
    m = BT.shape[1]
    kb = np.empty(m)
    for i in range(n):
        row = out[i]
        for j in range(m):
            row[j] = 0.0
        for d in range(D):
            a = A[i, d]
            for j in range(m):
                t = a - BT[d, j]
                row[j] += t * t
        for j in range(m):
            row[j] *= scale
        _exp_scratch(row, kb)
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


@njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz"}, boundscheck=False)
def dense_estep(X, YT, logc, lout, inv2s, nx, nyT, inv_tau, use_normals, lo, hi, nup):  # pragma: no cover
    """Numba kernel of :func:`estep_dense` for the target rows ``lo:hi``: one column of P at a
    time (``M`` values, in cache), never an ``M x block`` matrix; distances and the log-sum-exp
    maximum in one pass, ``exp`` and the normaliser in two, the sums in one.

    ``YT`` (D, M) the moved source transposed (contiguous), ``logc`` (M,), ``lout`` (or -inf),
    ``inv2s = -1 / (2 sigma^2)``; ``nx`` (N, D) and ``nyT`` (D, M) the normals when
    ``use_normals``. Writes ``nup[lo:hi]``; returns ``nu`` (M,) and ``PX`` transposed (D, M),
    the sums over these rows only. The sums are reassociated (SIMD), so they differ from numpy's
    by rounding; the result depends only on the inputs and ``lo, hi``."""
    D, M = YT.shape
    nu = np.zeros(M)
    PXT = np.zeros((D, M))
    L = np.empty(M)
    kb = np.empty(M)
    for n in range(lo, hi):
        # log of (1 - w) a_m phi_mn (+ the normals' term); the 2-D and 3-D loops written out
        # so that they vectorise
        if D == 3:
            x0, x1, x2 = X[n, 0], X[n, 1], X[n, 2]
            for m in range(M):
                t0 = YT[0, m] - x0
                t1 = YT[1, m] - x1
                t2 = YT[2, m] - x2
                L[m] = (t0 * t0 + t1 * t1 + t2 * t2) * inv2s + logc[m]
        elif D == 2:
            x0, x1 = X[n, 0], X[n, 1]
            for m in range(M):
                t0 = YT[0, m] - x0
                t1 = YT[1, m] - x1
                L[m] = (t0 * t0 + t1 * t1) * inv2s + logc[m]
        else:
            for m in range(M):
                L[m] = 0.0
            for d in range(D):
                xd = X[n, d]
                for m in range(M):
                    t = YT[d, m] - xd
                    L[m] += t * t
            for m in range(M):
                L[m] = L[m] * inv2s + logc[m]
        if use_normals:
            for m in range(M):
                dot = 0.0
                for d in range(D):
                    dot += nyT[d, m] * nx[n, d]
                L[m] += (abs(dot) - 1.0) * inv_tau
        a = lout
        for m in range(M):
            a = max(a, L[m])
        if a == -np.inf:
            nup[n] = 0.0
            continue
        _exp_scratch(L, kb, a)
        den = 0.0
        for m in range(M):
            den += L[m]
        if lout > -np.inf:
            den += np.exp(lout - a)
        inv = 1.0 / den
        tot = 0.0
        if D == 3:
            x0, x1, x2 = X[n, 0], X[n, 1], X[n, 2]
            for m in range(M):
                p = L[m] * inv
                nu[m] += p
                tot += p
                PXT[0, m] += p * x0
                PXT[1, m] += p * x1
                PXT[2, m] += p * x2
        else:
            for m in range(M):
                p = L[m] * inv
                L[m] = p
                nu[m] += p
                tot += p
            for d in range(D):
                xd = X[n, d]
                for m in range(M):
                    PXT[d, m] += L[m] * xd
        nup[n] = tot
    return nu, PXT


@njit(cache=True, nogil=True, boundscheck=False)
def scaled_lower(G, act, sq, c, shift, out):  # pragma: no cover
    """Lower triangle of ``out = shift I + c diag(sq) G[act][:, act] diag(sq)`` (``out`` (k, k)
    C-contiguous, ``act`` (k,) sorted row indices of ``G``, ``sq`` (k,)); the upper triangle is
    left as it was. One pass over half of the entries (numpy's scaled copy takes four over all);
    each entry is ``(G_ij * (c sq_i)) * sq_j``, as numpy would round it."""
    k = act.shape[0]
    full = k == G.shape[0]
    for i in range(k):
        si = c * sq[i]
        gi = G[act[i]]
        row = out[i]
        if full:
            for j in range(i + 1):
                row[j] = (gi[j] * si) * sq[j]
        else:
            for j in range(i + 1):
                row[j] = (gi[act[j]] * si) * sq[j]
        row[i] += shift
    return out
