"""Per-point uncertainty that the robot can trust.

The registration's posterior (BCPD's, ``FineResult.query_sigma_mm``, combined with the
along-stack step's, ``StackResult.query_std``) only knows the matching noise: 2.8 posterior
sigmas hold about 10 % of the errors, not 95 % (bench/results/uncertainty_fit.md). batloc
therefore reports a calibrated standard deviation per coordinate::

    sigma^2 = (k_post * sigma_post)^2 + floor^2 + visibility^2 / (n_seen + 1)

``n_seen`` is the number of scan points within the unseen-region gate's radius of the located
point: the error grows where the scan barely saw the surface. ``floor`` and ``visibility`` were
fitted by maximum likelihood (a Maxwell law for the 3D error) by bench/fit_uncertainty.py on
the support points of the digital-twin cases of seeds 300-305 of bench/bench_pipeline.py's draw
(preset B; cases another gate rejects left out); ``k_post`` is
kept at 1 so the reported sigma never falls below the posterior. A local surface-flatness term
was tried and did not predict the error (correlation -0.06), so it is not in the model. The fit
is checked on other cases in bench/results/table2.md ("errors within 2.8 sigma"). It is a model
of *this* twin: recalibrate it on a real cell's ground truth before trusting it there.
"""
from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["UncertaintyConfig", "calibrated_sigma"]


class UncertaintyConfig(BaseModel):
    """Coefficients of the calibrated uncertainty (mm unless stated)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    posterior_scale: float = Field(1.0, ge=0, description="k_post: multiplies BCPD's posterior std")
    floor_mm: float = Field(0.05, ge=0, description="error floor of every point")
    visibility_mm: float = Field(1.78, ge=0, description="term that grows as fewer scan points see the point")


def calibrated_sigma(sigma_post: np.ndarray, n_seen: np.ndarray, cfg: UncertaintyConfig) -> np.ndarray:
    """The reported standard deviation per coordinate (mm) of each support point; see the module doc."""
    sp = np.asarray(sigma_post, float)
    var = (cfg.posterior_scale * sp) ** 2 + cfg.floor_mm ** 2 \
        + cfg.visibility_mm ** 2 / (np.asarray(n_seen, float) + 1.0)
    return np.sqrt(var)
