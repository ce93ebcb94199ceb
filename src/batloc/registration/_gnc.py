"""Rotation by graduated non-convexity with a truncated least squares cost (GNC-TLS).

Solves ``min_R sum_k min(|b_k - R a_k|^2 / nb^2, cbar2)`` over the TIMs ``(a_k, b_k)``
(Yang, Antonante, Tzoumas & Carlone, RA-L 2020, used in TEASER Sec. V-B): alternate a
weighted Procrustes step and the closed-form weight update of the Geman-McClure-style
surrogate whose control parameter ``mu`` grows by ``gnc_factor`` until the weights settle.

``yaw_axis`` restricts the rotation to one about a fixed unit axis (after a fixed
pre-rotation), the "upright" search of the coarse stage.
"""
from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["clique_rotation", "gnc_tls_rotation"]


@njit(cache=True)
def _procrustes(A, B, w):
    """The rotation maximising ``sum_k w_k b_k . R a_k`` (weighted Procrustes on SO(3)).

    Horn's closed form (J. Opt. Soc. Am. A 4(4), 1987): the unit quaternion of ``R`` is the
    eigenvector of the largest eigenvalue of a symmetric 4 x 4 matrix built from
    ``H = sum_k w_k a_k b_k^T``; found by cyclic Jacobi rotations. Same optimum as the SVD of
    ``H`` with the determinant correction, without a LAPACK call per GNC iteration (the call's
    fixed cost dominated the rotation step for the few TIMs of a small clique).
    """
    H = np.zeros((3, 3))
    for k in range(A.shape[0]):
        wk = w[k]
        if wk == 0.0:
            continue
        for r in range(3):
            for c in range(3):
                H[r, c] += wk * A[k, r] * B[k, c]
    N = np.empty((4, 4))
    N[0, 0] = H[0, 0] + H[1, 1] + H[2, 2]
    N[1, 1] = H[0, 0] - H[1, 1] - H[2, 2]
    N[2, 2] = -H[0, 0] + H[1, 1] - H[2, 2]
    N[3, 3] = -H[0, 0] - H[1, 1] + H[2, 2]
    N[0, 1] = N[1, 0] = H[1, 2] - H[2, 1]
    N[0, 2] = N[2, 0] = H[2, 0] - H[0, 2]
    N[0, 3] = N[3, 0] = H[0, 1] - H[1, 0]
    N[1, 2] = N[2, 1] = H[0, 1] + H[1, 0]
    N[1, 3] = N[3, 1] = H[2, 0] + H[0, 2]
    N[2, 3] = N[3, 2] = H[1, 2] + H[2, 1]
    q = _sym4_top_eigvec(N)
    return _quat_to_rot(q[0], q[1], q[2], q[3])


@njit(cache=True)
def _sym4_top_eigvec(N):
    """Unit eigenvector of the largest eigenvalue of the symmetric 4 x 4 ``N`` (cyclic Jacobi)."""
    V = np.eye(4)
    for _sweep in range(50):
        off = 0.0
        tot = 0.0
        for p in range(4):
            tot += N[p, p] * N[p, p]
            for r in range(p + 1, 4):
                off += N[p, r] * N[p, r]
        if off <= 1e-32 * (tot + 2.0 * off) or off == 0.0:
            break
        for p in range(3):
            for r in range(p + 1, 4):
                apr = N[p, r]
                if apr == 0.0:
                    continue
                theta = (N[r, r] - N[p, p]) / (2.0 * apr)
                t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
                if theta < 0.0:
                    t = -t
                c = 1.0 / np.sqrt(t * t + 1.0)
                s = t * c
                for k in range(4):  # columns p, r of N
                    nkp = N[k, p]
                    nkr = N[k, r]
                    N[k, p] = c * nkp - s * nkr
                    N[k, r] = s * nkp + c * nkr
                for k in range(4):  # rows p, r
                    npk = N[p, k]
                    nrk = N[r, k]
                    N[p, k] = c * npk - s * nrk
                    N[r, k] = s * npk + c * nrk
                for k in range(4):
                    vkp = V[k, p]
                    vkr = V[k, r]
                    V[k, p] = c * vkp - s * vkr
                    V[k, r] = s * vkp + c * vkr
    best = 0
    for p in range(1, 4):
        if N[p, p] > N[best, best]:
            best = p
    q = V[:, best].copy()
    return q / np.sqrt(np.sum(q * q))


@njit(cache=True)
def _quat_to_rot(w, x, y, z):
    R = np.empty((3, 3))
    R[0, 0] = w * w + x * x - y * y - z * z
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = w * w - x * x + y * y - z * z
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = w * w - x * x - y * y + z * z
    return R


@njit(cache=True)
def _axis_rot(u, psi):
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return np.eye(3) + np.sin(psi) * K + (1.0 - np.cos(psi)) * (K @ K)


@njit(cache=True)
def _yaw(A, B, w, u):
    s = 0.0
    c = 0.0
    for k in range(A.shape[0]):
        wk = w[k]
        if wk == 0.0:
            continue
        a = A[k]
        b = B[k]
        au = a[0] * u[0] + a[1] * u[1] + a[2] * u[2]
        bu = b[0] * u[0] + b[1] * u[1] + b[2] * u[2]
        cx = a[1] * b[2] - a[2] * b[1]
        cy = a[2] * b[0] - a[0] * b[2]
        cz = a[0] * b[1] - a[1] * b[0]
        s += wk * (cx * u[0] + cy * u[1] + cz * u[2])
        c += wk * (a[0] * b[0] + a[1] * b[1] + a[2] * b[2] - au * bu)
    return _axis_rot(u, np.arctan2(s, c))


@njit(cache=True)
def _gnc(A, B, nb2, gnc_factor, max_iter, cost_thr, use_yaw, u):
    K = A.shape[0]
    w = np.ones(K)
    r2 = np.empty(K)
    R = np.eye(3)
    mu = 1.0
    prev_cost = np.inf
    it = 0
    for it in range(max_iter):
        R = _yaw(A, B, w, u) if use_yaw else _procrustes(A, B, w)
        for k in range(K):
            s = 0.0
            for d in range(3):
                e = B[k, d] - (R[d, 0] * A[k, 0] + R[d, 1] * A[k, 1] + R[d, 2] * A[k, 2])
                s += e * e
            r2[k] = s
        if it == 0:
            rmax = r2.max()
            mu = 1.0 / (2.0 * rmax / nb2 - 1.0)
            if mu <= 0.0:  # every residual is within the bound: plain least squares is TLS optimal
                break
        th1 = (mu + 1.0) / mu * nb2
        th2 = mu / (mu + 1.0) * nb2
        cost = 0.0
        for k in range(K):
            cost += w[k] * r2[k]
            if r2[k] >= th1:
                w[k] = 0.0
            elif r2[k] <= th2:
                w[k] = 1.0
            else:
                w[k] = np.sqrt(nb2 * mu * (mu + 1.0) / r2[k]) - mu
        if abs(cost - prev_cost) < cost_thr:
            break
        prev_cost = cost
        mu *= gnc_factor
    return R, w, r2, it + 1


@njit(cache=True)
def clique_rotation(src, dst, clique, scale, complete, nb2, gnc_factor, max_iter, cost_thr, R_out):
    """GNC-TLS rotation over the TIMs of a clique, in one compiled call (TEASER's rotation step).

    The TIMs are ``(scale (src_j - src_i), dst_j - dst_i)`` for the pairs of ``clique`` (ids
    into ``src``/``dst``): every pair ``p < q`` in row-major order (``np.triu_indices``) when
    ``complete`` or ``len(clique) <= 3``, else the ring ``(clique[p], clique[p + 1 mod K])``.
    Writes the rotation into ``R_out`` (3, 3) and returns the ids (ascending) of the clique
    members in at least one inlier TIM (``|b - R a|^2 <= nb2``); ``nb2`` is
    ``noise_bound^2 cbar2`` as in :func:`gnc_tls_rotation`.
    """
    k = clique.shape[0]
    full = complete or k <= 3
    m = k * (k - 1) // 2 if full else k
    ti = np.empty(m, dtype=np.int64)
    tj = np.empty(m, dtype=np.int64)
    if full:
        r = 0
        for p in range(k):
            for q in range(p + 1, k):
                ti[r] = clique[p]
                tj[r] = clique[q]
                r += 1
    else:
        for p in range(k):
            ti[p] = clique[p]
            tj[p] = clique[(p + 1) % k]
    A = np.empty((m, 3))
    B = np.empty((m, 3))
    for r in range(m):
        i = ti[r]
        j = tj[r]
        for d in range(3):
            A[r, d] = scale * (src[j, d] - src[i, d])
            B[r, d] = dst[j, d] - dst[i, d]
    R, _, r2, _ = _gnc(A, B, nb2, gnc_factor, max_iter, cost_thr, False, np.zeros(3))
    for r in range(3):
        for c in range(3):
            R_out[r, c] = R[r, c]
    used = np.zeros(src.shape[0], dtype=np.bool_)
    for r in range(m):
        if r2[r] <= nb2:
            used[ti[r]] = True
            used[tj[r]] = True
    return np.flatnonzero(used)


def gnc_tls_rotation(a: np.ndarray, b: np.ndarray, noise_bound: float, cbar2: float = 1.0,
                     gnc_factor: float = 1.4, max_iterations: int = 100,
                     cost_threshold: float = 1e-6, yaw_axis: np.ndarray | None = None):
    """Robust rotation ``b ~ R a`` by GNC-TLS.

    Parameters
    ----------
    a, b : ndarray, shape (K, 3)
        Measurement pairs (TIMs, already scaled), same units as ``noise_bound``.
    noise_bound : float
        Inlier bound on ``|b_k - R a_k|`` (for TIMs: twice the point noise bound).
    cbar2 : float
        TLS truncation, squared, in units of ``noise_bound``.
    gnc_factor, max_iterations, cost_threshold :
        GNC schedule: ``mu`` grows by ``gnc_factor`` per iteration; stop after
        ``max_iterations`` or when the weighted cost changes by less than ``cost_threshold``.
    yaw_axis : ndarray, shape (3,), or None
        When given, ``R`` is restricted to rotations about this unit axis.

    Returns
    -------
    R : ndarray, shape (3, 3)
    inliers : ndarray of bool, shape (K,)
        ``|b_k - R a_k|^2 <= cbar2 noise_bound^2``.
    n_iterations : int
    """
    a = np.ascontiguousarray(a, dtype=np.float64)
    b = np.ascontiguousarray(b, dtype=np.float64)
    nb2 = max(float(noise_bound) ** 2 * float(cbar2), 1e-16)
    use_yaw = yaw_axis is not None
    u = np.zeros(3) if yaw_axis is None else np.asarray(yaw_axis, dtype=np.float64)
    R, _, r2, it = _gnc(a, b, nb2, float(gnc_factor), int(max_iterations), float(cost_threshold),
                        use_yaw, u)
    return R, r2 <= nb2, int(it)
