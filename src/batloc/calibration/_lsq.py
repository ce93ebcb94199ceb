"""Least-squares fit of a corner model that drops corners far off the model and refits."""
from __future__ import annotations

import logging

import numpy as np

from ._config import BoardConfig

log = logging.getLogger(__name__)

__all__ = ["fit_corners"]


def fit_corners(residuals, n_params: int, kk: np.ndarray, ii: np.ndarray, meas: np.ndarray,
                cfg: BoardConfig, what: str, max_rounds: int = 3):
    """Minimise ``residuals(p, kk, ii, meas)`` (flat, 3 per corner, mm) from ``p = 0``.

    Parameters
    ----------
    residuals : callable
        ``(p (n_params,), kk (M,), ii (M,), meas (M, 3)) -> (3M,)``: capture index, corner
        index and measured 3D corner of each row.
    n_params : int
    kk, ii, meas : ndarray
    cfg : BoardConfig
        ``outlier_floor_mm`` and ``outlier_sigmas`` set the rejection threshold.
    what : str
        Named in the log.

    Returns
    -------
    sol : scipy.optimize.OptimizeResult
        The last fit (its ``fun`` matches the returned rows).
    kk, ii, meas : ndarray
        The rows kept.
    """
    from scipy.optimize import least_squares

    p = np.zeros(n_params)
    for _ in range(max_rounds):
        sol = least_squares(residuals, p, args=(kk, ii, meas), x_scale="jac", method="lm",
                            xtol=1e-12, ftol=1e-12)
        p = sol.x
        r = np.linalg.norm(sol.fun.reshape(-1, 3), axis=1)
        thr = max(cfg.outlier_floor_mm, cfg.outlier_sigmas * np.median(r) / 1.54)
        keep = r <= thr
        if keep.all() or keep.sum() < n_params:
            break
        log.info("%s: dropping %d corners off the model", what, int((~keep).sum()))
        kk, ii, meas = kk[keep], ii[keep], meas[keep]
    else:  # the last round dropped rows: fit once more so sol matches them
        sol = least_squares(residuals, p, args=(kk, ii, meas), x_scale="jac", method="lm",
                            xtol=1e-12, ftol=1e-12)
    return sol, kk, ii, meas
