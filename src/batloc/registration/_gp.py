"""Gaussian-process interpolation of the BCPD displacement field (BCPD++, private).

The registration's posterior over the displacement is ``v(.) = Q(.) w`` with
``w ~ N(w_hat, S)`` per coordinate (``Q`` the kernel basis' feature map, see ``_nystrom``), and
the prior ``v ~ GP(0, k / lambda)``. At a new point ``q`` the posterior mean is
``Q(q) w_hat`` and the per-coordinate variance is

    var(q) = Q(q) S Q(q)^T + max(k(q, q) - sum_i lam_i Q_i(q)^2, 0) / lambda

(the second term is the prior variance the basis does not see: ~0 near the registered
points, ``k(0)/lambda`` far from them).
"""
from __future__ import annotations

import numpy as np

from ._nystrom import KernelBasis


def posterior_var_from_features(F: np.ndarray, S: np.ndarray, basis: KernelBasis, lmbd: float,
                                include_prior_residual: bool = True) -> np.ndarray:
    """Per-coordinate posterior variance of ``v`` at points with features ``F`` (K, r)."""
    var = np.einsum("ij,ij->i", F @ S, F)
    if include_prior_residual:
        resid = basis.k0 - np.einsum("ij,j,ij->i", F, basis.lam, F)
        var += np.maximum(resid, 0.0) / lmbd
    return np.maximum(var, 0.0)


def interpolate(query: np.ndarray, basis: KernelBasis, w: np.ndarray, S: np.ndarray, lmbd: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """Displacement mean (K, D) and per-coordinate variance (K,) at ``query`` (K, D).

    All in normalised source units.
    """
    F = basis.features(query)
    return F @ w, posterior_var_from_features(F, S, basis, lmbd)
