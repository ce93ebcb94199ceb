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
*this* twin: recalibrate it on a real cell's ground truth before trusting it there:
:func:`read_truth_cases` reads a folder of the cell's own results with measured truth,
:func:`fit_uncertainty` refits ``floor`` and ``visibility`` (``batloc calibrate uncertainty``).

How much data the fit needs (``MIN_POINTS``, ``MIN_CASES``): the Fisher information of one
Maxwell-distributed error about its log variance is 3/2 (three coordinates), so n points fix one
sigma to a relative standard error of 1/sqrt(6 n); the share of errors within 2.8 sigma moves by
2.8 * chi_3(2.8) = 0.35 per unit relative error of sigma. 30 points hold sigma to +-7 % and the
coverage at 2.8 sigma to about +-2.5 points (0.95 +- 0.025), the coarsest calibration worth
writing down; with two coefficients and points that are not independent (a case's points share
its rigid error) this is a lower bound, so the points must also come from at least 3 cases.
The fit's own standard errors (``report["floor_se_mm"]``, ``report["visibility_se_mm"]``) say
how well the data at hand pins each coefficient.
"""
from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .errors import InputError

__all__ = ["UncertaintyConfig", "calibrated_sigma", "coverage", "fit_uncertainty", "maxwell_neg_log_lik",
           "TruthCases", "read_truth_cases", "MIN_POINTS", "MIN_CASES", "COVERAGE_K"]

MIN_POINTS = 30
"""Fewest support points :func:`fit_uncertainty` accepts (see the module doc)."""
MIN_CASES = 3
"""...from at least this many cases."""
COVERAGE_K = 2.8
"""A Maxwell law (the 3D error of a point with the same sigma on each coordinate) holds 95 % of
the errors within 2.8 sigma."""


class UncertaintyConfig(BaseModel):
    """Coefficients of the calibrated uncertainty (mm unless stated)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    posterior_scale: float = Field(1.0, ge=0, description="k_post: multiplies BCPD's posterior std (factor)")
    floor_mm: float = Field(0.0, ge=0, description="error floor of every point (mm)")
    visibility_mm: float = Field(0.18, ge=0, description="term that grows as fewer scan points see the point (mm)")
    vertical_gap_scale: float = Field(1.0, ge=0, description="multiplies the vertical gap (quality.vertical_gap_mm: "
                                      "how differently the top faces and the side faces of a stack lying on its "
                                      "side moved up) that a point on a side face carries in its sigma (factor)")


def calibrated_sigma(sigma_post: np.ndarray, n_seen: np.ndarray, cfg: UncertaintyConfig) -> np.ndarray:
    """The reported standard deviation per coordinate (mm) of each support point; see the module doc."""
    sp = np.asarray(sigma_post, float)
    var = (cfg.posterior_scale * sp) ** 2 + cfg.floor_mm ** 2 \
        + cfg.visibility_mm ** 2 / (np.asarray(n_seen, float) + 1.0)
    return np.sqrt(var)


def coverage(errors_mm: np.ndarray, sigma_mm: np.ndarray, k: float = COVERAGE_K) -> float:
    """Share of the 3D errors within ``k`` times their per-coordinate sigma.

    Parameters
    ----------
    errors_mm, sigma_mm : ndarray, shape (N,)
        3D error of each point and its reported sigma per coordinate (mm).
    k : float
        2.8 holds 95 % of a Maxwell law, 3.4 holds 99 %.

    Returns
    -------
    float
        In [0, 1]; nan for no points.
    """
    e = np.asarray(errors_mm, float)
    s = np.asarray(sigma_mm, float)
    return float(np.mean(e <= k * s)) if e.size else float("nan")


def maxwell_neg_log_lik(var_mm2: np.ndarray, errors_mm: np.ndarray) -> float:
    """Negative log-likelihood of 3D errors under a Maxwell law, up to a constant.

    ``p(e) = sqrt(2/pi) e^2 / s^3 exp(-e^2 / 2 s^2)``, ``s^2 = var_mm2`` per coordinate; the terms
    that do not depend on ``s`` (``-2 log e`` and the constant) are dropped.

    Parameters
    ----------
    var_mm2, errors_mm : ndarray, shape (N,)
        Variance per coordinate (mm^2) and 3D error (mm) of each point.
    """
    v = np.asarray(var_mm2, float)
    e = np.asarray(errors_mm, float)
    return float(np.sum(1.5 * np.log(v) + e ** 2 / (2.0 * v)))


def fit_uncertainty(errors_mm: np.ndarray, sigma_posterior_mm: np.ndarray, seen_points: np.ndarray, *,
                    min_points: int = MIN_POINTS, cases: np.ndarray | None = None, min_cases: int = MIN_CASES,
                    extra_sigma_mm: np.ndarray | None = None, posterior_scale: float = 1.0,
                    ) -> tuple[UncertaintyConfig, dict]:
    """Fit ``floor`` and ``visibility`` of :func:`calibrated_sigma` by maximum likelihood.

    The 3D error of each point is taken as Maxwell distributed with per-coordinate variance
    ``(k_post sigma_post)^2 + floor^2 + visibility^2 / (n_seen + 1) + extra^2``; ``k_post``
    (``posterior_scale``) is held fixed (1: the reported sigma never falls below the posterior).

    Parameters
    ----------
    errors_mm : ndarray, shape (N,)
        3D error of each support point against measured truth (mm).
    sigma_posterior_mm : ndarray, shape (N,)
        The registration's posterior sigma (``quality.per_point[].sigma_posterior_mm``, mm).
    seen_points : ndarray of int, shape (N,)
        Scan points near each located point (``quality.per_point[].seen_points``).
    min_points : int
        Fewest points accepted (default :data:`MIN_POINTS`).
    cases : ndarray, shape (N,), optional
        Which case each point comes from; with it, at least ``min_cases`` distinct cases are needed.
    min_cases : int
        Fewest cases accepted when ``cases`` is given.
    extra_sigma_mm : ndarray, shape (N,), optional
        Known further terms of each point's sigma (the contact term), added in quadrature.
    posterior_scale : float
        ``k_post``, kept as given.

    Returns
    -------
    config : UncertaintyConfig
    report : dict
        ``n_points``, ``n_cases`` (None without ``cases``), ``floor_mm``, ``visibility_mm``,
        ``floor_se_mm``, ``visibility_se_mm`` (standard errors from the expected Fisher
        information; None where the estimate sits at 0), ``posterior_scale``,
        ``neg_log_lik``, ``converged``, ``coverage`` (share within :data:`COVERAGE_K` sigma, refitted).

    Raises
    ------
    InputError
        Fewer than ``min_points`` points or ``min_cases`` cases, mismatched shapes, or
        non-finite / negative values.
    """
    from scipy.optimize import minimize

    e = np.asarray(errors_mm, float).ravel()
    sp = np.asarray(sigma_posterior_mm, float).ravel()
    n = np.asarray(seen_points, float).ravel()
    ex = np.zeros_like(e) if extra_sigma_mm is None else np.asarray(extra_sigma_mm, float).ravel()
    if not (len(e) == len(sp) == len(n) == len(ex)) or (cases is not None and len(cases) != len(e)):
        raise InputError(None, f"errors ({len(e)}), posterior sigmas ({len(sp)}), seen points ({len(n)}) "
                         "and the other per-point inputs must have one value per point")
    for name, a in (("errors", e), ("posterior sigmas", sp), ("seen points", n), ("extra sigmas", ex)):
        if not np.all(np.isfinite(a)) or np.any(a < 0):
            raise InputError(None, f"{name} must be finite and >= 0")
    n_cases = None if cases is None else len(set(np.asarray(cases).tolist()))
    if len(e) < min_points or (n_cases is not None and n_cases < min_cases):
        have = f"{len(e)} points" + ("" if n_cases is None else f" from {n_cases} cases")
        raise InputError(None, f"too little data to fit the uncertainty: {have}; need at least {min_points} "
                         f"points with measured truth from at least {min_cases} cases")
    base = (posterior_scale * sp) ** 2 + ex ** 2
    x = 1.0 / (n + 1.0)
    tiny = 1e-12  # keeps the variance positive where posterior and floor are both 0

    def nll(p):  # in the variances (floor^2, visibility^2): no false stationary point at 0
        v = base + p[0] + p[1] * x + tiny
        r = 1.5 / v - e ** 2 / (2.0 * v ** 2)  # d nll_i / d v_i
        return maxwell_neg_log_lik(v, e), np.array([np.sum(r), np.sum(r * x)])

    # starts: all the excess variance in the floor, in the visibility term, or split
    excess = max(float(np.mean(e ** 2) / 3.0 - np.mean(base)), 1e-6)
    vis0 = excess / max(float(np.mean(x)), 1e-9)
    starts = [(excess, 0.0), (0.0, vis0), (excess / 2, vis0 / 2)]
    fits = [minimize(nll, x0=s0, jac=True, method="L-BFGS-B", bounds=[(0, None), (0, None)]) for s0 in starts]
    best = min(fits, key=lambda f: f.fun)
    floor, vis = (math.sqrt(max(float(c), 0.0)) for c in best.x)
    # expected Fisher information in (floor^2, visibility^2): sum 3/(2 v^2) [1, x] [1, x]^T
    v = base + floor ** 2 + vis ** 2 * x + tiny
    w = 1.5 / v ** 2
    info = np.array([[np.sum(w), np.sum(w * x)], [np.sum(w * x), np.sum(w * x * x)]])
    try:
        cov = np.linalg.inv(info)
        se_var = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        se_var = np.array([np.inf, np.inf])

    def se(val, s_var):  # delta method: se(c) = se(c^2) / 2c
        return float(s_var / (2 * val)) if val > 1e-6 else None

    cfg = UncertaintyConfig(posterior_scale=posterior_scale, floor_mm=floor, visibility_mm=vis)
    report = {
        "n_points": int(len(e)), "n_cases": n_cases, "floor_mm": floor, "visibility_mm": vis,
        "floor_se_mm": se(floor, se_var[0]), "visibility_se_mm": se(vis, se_var[1]),
        "posterior_scale": float(posterior_scale), "neg_log_lik": float(best.fun), "converged": bool(best.success),
        "coverage": coverage(e, np.sqrt(v - tiny)),
    }
    return cfg, report


@dataclass(frozen=True)
class TruthCases:
    """Support points of a cell's own localized cases with measured truth (robot frame, mm).

    Attributes
    ----------
    case : ndarray of str, shape (N,)
        The case (subfolder name) of each point.
    ids : ndarray of str, shape (N,)
    errors_mm : ndarray, shape (N,)
        3D distance between the localized ``robot`` point and the measured one.
    sigma_mm : ndarray, shape (N,)
        The sigma the result reported (what the robot was told).
    sigma_posterior_mm : ndarray, shape (N,)
    seen_points : ndarray of int, shape (N,)
    contact_sigma_mm : ndarray, shape (N,)
        The contact term of each point's sigma (0 away from contact regions), from the result's
        ``contact_distance_mm`` and its ``parameters.contact``.
    status : ndarray of str, shape (N,)
    skipped : tuple of (str, str)
        ``(case, why)`` for each subfolder left out.
    """

    case: np.ndarray
    ids: np.ndarray
    errors_mm: np.ndarray
    sigma_mm: np.ndarray
    sigma_posterior_mm: np.ndarray
    seen_points: np.ndarray
    contact_sigma_mm: np.ndarray
    status: np.ndarray
    skipped: tuple[tuple[str, str], ...] = ()

    @property
    def n_cases(self) -> int:
        return len(set(self.case.tolist()))


MAX_CASE_MEDIAN_ERROR_MM = 25.0
"""A case whose median error exceeds this is refused: truth in metres or in another frame."""
_RESULT_SCHEMA = "batloc.localization/2"


def _read_truth_csv(path: Path) -> dict[str, np.ndarray]:
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
            header = rows[0].keys() if rows else []
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise InputError(path, f"cannot read: {e}") from None
    need = ("id", "robot_x", "robot_y", "robot_z")
    if not rows or any(c not in header for c in need):
        raise InputError(path, f"needs a header with columns {','.join(need)} and one row per touched point")
    out = {}
    for line, r in enumerate(rows, start=2):
        try:
            out[str(r["id"]).strip()] = np.array([float(r[c]) for c in need[1:]])
        except (TypeError, ValueError):
            raise InputError(path, f"line {line}: robot_x, robot_y, robot_z must be numbers (mm)") from None
    return out


def _read_case(d: Path, rows: list) -> str | None:
    """Append the case's usable points to ``rows``; return why it is skipped, or None."""
    from .contact import ContactConfig, contact_term

    res_p, truth_p = d / "result.json", d / "truth.csv"
    if not res_p.is_file() or not truth_p.is_file():
        return "needs result.json and truth.csv"
    try:
        res = json.loads(res_p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(res_p, f"not a readable result JSON: {e}") from None
    if not isinstance(res, dict) or res.get("schema") != _RESULT_SCHEMA:
        raise InputError(res_p, f"not a batloc localize result (schema {_RESULT_SCHEMA})")
    if res.get("status") == "rejected":
        return "rejected result (no coordinates)"
    params = res.get("parameters") or {}
    if params.get("stages") == "rigid":
        return "rigid-only result (its sigma is not the calibrated one)"
    try:
        per_point = {q["id"]: q for q in res["quality"]["per_point"]}
        points = list(res["points"])
        contact = ContactConfig.model_validate(params.get("contact") or {})
    except (KeyError, TypeError, ValueError):
        raise InputError(res_p, "lacks points or quality.per_point (sigma_posterior_mm, seen_points)") from None
    truth = _read_truth_csv(truth_p)
    got = []
    for p in points:
        pid, q = p.get("id"), per_point.get(p.get("id"))
        if p.get("robot") is None or pid not in truth or q is None:
            continue
        try:
            dist = q.get("contact_distance_mm")
            got.append((d.name, pid, float(np.linalg.norm(np.asarray(p["robot"], float) - truth[pid])),
                        float(p["sigma_mm"]), float(q["sigma_posterior_mm"]), int(q["seen_points"]),
                        float(contact_term(np.inf if dist is None else dist, contact)), str(p.get("status", ""))))
        except (KeyError, TypeError, ValueError):
            raise InputError(res_p, f"point {pid!r}: needs robot, sigma_mm, and sigma_posterior_mm and "
                             "seen_points in quality.per_point") from None
    if not got:
        has_robot = any(p.get("robot") is not None for p in points)
        return "no point with both robot coordinates and a truth row" if has_robot else \
            "no robot coordinates (no camera_to_robot in its calibration)"
    med = float(np.median([g[2] for g in got]))
    if med > MAX_CASE_MEDIAN_ERROR_MM:
        raise InputError(truth_p, f"median error {med:.1f} mm against the result's robot points: truth in "
                         "metres or in another frame? (robot frame, mm)")
    rows.extend(got)
    return None


def read_truth_cases(folder: str | Path) -> TruthCases:
    """Read a folder of the cell's own cases with measured truth.

    Each subfolder is one case: ``result.json`` (a ``batloc localize`` result, schema
    ``batloc.localization/2``) and ``truth.csv`` (``id,robot_x,robot_y,robot_z``: points touched
    with the robot's probe, mm; other columns ignored). Points without robot coordinates or without
    a truth row are left out; rejected and rigid-only results are skipped (``skipped`` says why).

    Raises
    ------
    InputError
        No such folder, a malformed result or truth file, a case far off its truth (units or
        frame), or no usable case (listing why each was skipped).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder (one subfolder per case with result.json and truth.csv)")
    rows: list = []
    skipped = []
    for d in sorted(p for p in folder.iterdir() if p.is_dir()):
        why = _read_case(d, rows)
        if why:
            skipped.append((d.name, why))
    if not rows:
        detail = "; ".join(f"{c}: {w}" for c, w in skipped[:3]) + (" ..." if len(skipped) > 3 else "")
        raise InputError(folder, "no usable case (subfolders with result.json and truth.csv)"
                         + (f": {detail}" if detail else ": no subfolders"))
    cols = list(zip(*rows))
    return TruthCases(case=np.array(cols[0]), ids=np.array(cols[1]), errors_mm=np.array(cols[2]),
                      sigma_mm=np.array(cols[3]), sigma_posterior_mm=np.array(cols[4]),
                      seen_points=np.array(cols[5], int), contact_sigma_mm=np.array(cols[6]),
                      status=np.array(cols[7]), skipped=tuple(skipped))
