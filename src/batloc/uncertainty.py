"""Per-point uncertainty that the robot can trust.

The registration's own error bar per support point, ``sigma_post``, combines three terms:
BCPD's posterior (``FineResult.query_sigma_mm``), the along-stack step's posterior
(``StackResult.query_std``) and that step's misfit (``StackResult.query_misfit``: how far the
faces of the point's cross-section still scatter about the fitted shift, i.e. how much the
section fails to move as one). BCPD's posterior alone holds about 10 % of the errors within 2.8
sigma instead of 95 %; the misfit is what predicts the large errors (correlation 0.41 with the
3D error on 31 twin cases). batloc reports a calibrated standard deviation per coordinate::

    sigma^2 = (k_post * sigma_post)^2 + floor^2 + visibility^2 / (n_seen + 1)

``n_seen`` is the number of scan points within the unseen-region gate's radius of the located
point. ``floor`` and ``visibility`` are fitted by maximum likelihood (a Maxwell law for the 3D
error) by bench/fit_uncertainty.py on the support points of the digital-twin cases of seeds
300-305 of bench/bench_pipeline.py's draw (preset B; cases another gate rejects left out); the
current fit (floor 0, visibility 0.18 mm) leaves the posterior to carry almost everything once
the misfit is in it; ``k_post`` is kept at 1 so the reported sigma never falls below the posterior. The fit is
checked on other cases in bench/results/table2.md ("errors within 2.8 sigma"). It is a model of
*this* twin: recalibrate it on a real cell's ground truth before trusting it there.
"""
from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["UncertaintyConfig", "calibrated_sigma"]


class UncertaintyConfig(BaseModel):
    """Coefficients of the calibrated uncertainty (mm unless stated)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    posterior_scale: float = Field(1.0, ge=0, description="k_post: multiplies BCPD's posterior std")
    floor_mm: float = Field(0.0, ge=0, description="error floor of every point")
    visibility_mm: float = Field(0.18, ge=0, description="term that grows as fewer scan points see the point")


def calibrated_sigma(sigma_post: np.ndarray, n_seen: np.ndarray, cfg: UncertaintyConfig) -> np.ndarray:
    """The reported standard deviation per coordinate (mm) of each support point; see the module doc."""
    sp = np.asarray(sigma_post, float)
    var = (cfg.posterior_scale * sp) ** 2 + cfg.floor_mm ** 2 \
        + cfg.visibility_mm ** 2 / (np.asarray(n_seen, float) + 1.0)
    return np.sqrt(var)
