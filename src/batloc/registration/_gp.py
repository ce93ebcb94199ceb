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

from dataclasses import dataclass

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


@dataclass(frozen=True)
class DisplacementField:
    """The registered deformation as a function of any source-frame point (BCPD++).

    ``transform(P)`` maps points ``P`` (K, D) given in the source's units and frame to the
    target's: ``sx * (s (p_n + v(p_n)) R^T + t) + mx`` with ``p_n = (p - my) / sy`` and ``v`` the
    posterior mean of the displacement; with ``return_std`` also the per-coordinate posterior
    std (K,) in target units.
    """

    basis: KernelBasis
    w: np.ndarray
    S: np.ndarray
    lmbd: float
    mx: np.ndarray
    sx: float
    my: np.ndarray
    sy: float
    s: float
    R: np.ndarray
    t: np.ndarray

    def transform(self, P, return_std: bool = False, chunk: int = 50_000):
        """Deformed points (K, D) in target units (and their std (K,) with ``return_std``)."""
        P = np.asarray(P, dtype=float)
        out = np.empty_like(P)
        std = np.empty(len(P)) if return_std else None
        Ww = None if return_std else self.basis.W @ self.w  # the mean alone needs k(P, B) @ (W w), not Q(P)
        for i in range(0, len(P), chunk):
            pn = (P[i:i + chunk] - self.my) / self.sy
            if return_std:
                F = self.basis.features(pn)
                v = F @ self.w
                var = posterior_var_from_features(F, self.S, self.basis, self.lmbd)
                std[i:i + chunk] = np.sqrt(var) * self.sx * self.s
            else:
                v = self.basis.kernel_times(pn, Ww)
            out[i:i + chunk] = self.sx * (self.s * (pn + v) @ self.R.T + self.t) + self.mx
        return (out, std) if return_std else out
