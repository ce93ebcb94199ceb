"""Quality gates: a wrong point sends a milling spindle into a cell, so every result is checked.

Two levels (``../shared/SPEC.md``):

- **Module gates** (wrong module, ambiguous pose, poor fit, implausible deformation, too much
  unexplained contact): each compares one measured quantity with a threshold from
  :class:`GateConfig` and, when it trips, adds one sentence to the reasons. A module gate that
  trips rejects the whole result: no camera/object/robot coordinates.
- **Point checks**: a point whose 1-sigma exceeds ``max_sigma_mm`` is ``uncertain``; one with
  fewer than ``min_seen_points`` scan points near it is ``unseen`` (with the reason: hidden by
  the fixture, or nothing scanned there). The module is then ``partial``; the robot mills only
  the ``ok`` points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["GateConfig", "GateInputs", "GateReport", "evaluate_gates", "POINT_CHECKS", "POINT_STATUSES"]

#: Per-point statuses, best first.
POINT_STATUSES = ("ok", "uncertain", "unseen")

#: The checks made per point (``level: "point"`` in :attr:`GateReport.checks`): tripping one makes
#: points ``uncertain`` or ``unseen`` (the module ``partial``), never rejects the module.
POINT_CHECKS = ("max_sigma_mm", "min_seen_points")


class GateConfig(BaseModel):
    """Thresholds of every quality gate (mm unless stated)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    min_rigid_inliers: int = Field(7, description="fewest feature correspondences consistent with the kept pose "
                                   "accepted (count). Was 12: in 3,366 campaign records no wrong input was refused by "
                                   "this gate alone, while 12 good cylindrical modules (cells in a holder: FPFH "
                                   "ambiguous, 7-11 consistent matches) were, every one fitted right (worst point "
                                   "1.12 mm); the other gates (flip margin, scan explained, coverage, deformation) "
                                   "refuse wrong poses with few inliers")
    min_rigid_inlier_ratio: float = Field(0.0, description="fewest inliers / correspondences accepted (fraction)")
    require_certificate: bool = Field(False, description="refuse a rigid pose the certifier did not certify")
    min_flip_margin: float = Field(0.05, description="least margin between the best pose and its flipped rival "
                                   "(fraction)")
    max_rigid_rmse_mm: float = Field(6.0, description="largest RMS distance of the rigidly placed reference to "
                                     "the scan (mm)")
    max_fit_residual_mm: float = Field(0.8, description="largest median distance of the fitted model to the scan (mm)")
    min_coverage: float = Field(0.80, description="least fraction of the fitted model with a scan point nearby "
                                "(fraction)")
    min_scan_explained: float = Field(0.85, description="least fraction of scan points near the fitted model "
                                      "(fraction)")
    near_mm: float = Field(2.0, description="distance that counts as 'nearby' for coverage and explanation (mm)")
    max_displacement_mm: float = Field(25.0, description="largest physically plausible support-point displacement "
                                       "(mm), or max_stack_growth of the stack's length where that is more")
    max_stack_growth: float = Field(0.15, ge=0.0, description="largest plausible change of the stack's length, as a "
                                    "fraction of the reference's length along its stack axis: cells have thickness "
                                    "tolerances of +-15 % and swell; a support point at one end of a grown stack "
                                    "moves by up to the whole change (twin: good prismatic stacks 30 mm longer, "
                                    "0.12 of 250 mm, were refused at 25 mm; a module type two cells shorter or "
                                    "longer moves them 55-77 mm)")
    max_lateral_displacement_mm: float = Field(6.0, description="largest displacement across the stack axis (mm): "
                                               "cells swell in thickness and bulge a few mm, they do not widen")
    max_stack_irregularity_mm: float = Field(4.0, description="where undeclared contact regions were found, the "
                                             "largest departure of the support points' fitted motion along the "
                                             "stack from a steady growth (mm, quality.stack_irregularity): fits "
                                             "dragged onto a pallet and jaws not given as --fixture departed 8.1 "
                                             "and 8.7 mm, their points 10 mm off with sigma 0.7 mm, and 4.95 mm "
                                             "once fitted clear of the contact (6161/21: points 2.4-3.9 mm off, "
                                             "sigma 0.6 mm); good cases with contact 0.6-2.4 mm. Without contact: "
                                             "max_stack_irregularity_free_mm")
    max_stack_irregularity_free_mm: float = Field(7.0, description="the same where nothing undeclared touches "
                                                  "the module (mm): a pouch module with two views missing was "
                                                  "registered a cell off in its middle, 7.5 mm off the line, points "
                                                  "10 mm off with sigma 0.6 mm (held-out case 9393/209), while a good "
                                                  "Table 2 module whose cells grew unevenly departs 6.5 mm: a thin "
                                                  "margin, a local measure would separate them better")
    max_stack_strain: float = Field(0.25, gt=0.0, description="largest strain along the stack (fraction) that the "
                                    "fitted motion implies between cross-sections of the model 20 mm or more apart "
                                    "(batloc.quality.stack_strain): a cell's thickness changes by at most its "
                                    "+-15 % tolerance, plus the fit's scatter over 20 mm. A vertical pouch on a "
                                    "pallet in jaws not given as --fixture had part of its stack slid a cell pitch "
                                    "(0.33; 18 ok welds 9-10.6 mm off with sigma 0.5-0.6, under every other gate: "
                                    "held-out case 2468/774); 40 good cases of that campaign, every family: "
                                    "0.02-0.17")
    max_section_tilt_deg: float = Field(1.5, gt=0.0, description="largest angle by which the fit turns cross-sections "
                                        "of the stack against each other (degrees, batloc.quality.section_tilt): "
                                        "cells swell in thickness nearly evenly over their faces, so the sections "
                                        "stay parallel. A vertical pouch on posts with two adjacent views missing "
                                        "had its lower end sheared along the stack on the side no view saw (3.4; "
                                        "bottom strap points 2-3 mm off with sigma 0.5: held-out case 2468/920); 40 "
                                        "good cases of that campaign, every family: 0.05-0.51")
    max_lateral_shift_mm: float = Field(2.0, description="largest mean motion of the whole deformed model across "
                                        "the stack axis, from the rigid pose (mm): swelling and bulging average "
                                        "out across the stack, a slide of the whole module does not (two "
                                        "adjacent views missing: BCPD++ slid a module 3.1 mm along an end face "
                                        "that no view saw, its sigma 0.3 mm)")
    max_lateral_deformation_mm: float = Field(
        1.8, description="largest median bending of the fitted model across the stack axis beyond a rigid motion "
        "(mm, batloc.quality.lateral_deformation): a swelling module moves along its stack and bulges only at its "
        "sides (twin, 29 accepted good cases of campaigns 5858 and 7373, every family and fixture: 0.05-1.02 mm, and "
        "1.55 mm for a horizontal prismatic stack on a block not given); a horizontal pouch stack on a pallet in "
        "jaws not given as --fixture was bent 2.02 mm, every weld 1.8 mm off sideways with sigma 0.35 mm "
        "(held-out 6868/38)")
    max_sigma_mm: float = Field(0.6, description="largest accepted support-point uncertainty (mm, 1 sigma): "
                                "2 mm milling tolerance / 3.3, so the tolerance holds 99 % of such a point's "
                                "errors (at 0.7 mm, 2.8 sigma and 95 %, two held-out modules in jaws had ok points "
                                "2.1-2.3 mm off with sigma 0.67-0.70)")
    seen_radius_mm: float = Field(3.0, description="a support point needs scan points within this radius (mm)...")
    min_seen_points: int = Field(3, description="...at least this many (count), else it lies where the scan saw "
                                 "nothing")
    max_point_offset_mm: float = Field(5.0, description="support points farther than this from the reference "
                                       "surface are refused as bad input (mm)")
    min_stack_periodicity: float = Field(0.5, description="least repetition score (dimensionless) of the stack "
                                         "axis found from the reference (twin CAD: 0.74-1.00; a sparse or noisy "
                                         "scanned reference can fall below): a wrong axis would steer the "
                                         "along-stack step wrong; give reference.placement.stack_axis instead")
    max_contact_fraction: float = Field(0.35, description="largest fraction of the scan in contact regions "
                                        "(touching the module, not explained by it) accepted (fraction)")
    max_view_gap_mm: float = Field(0.5, description="largest misalignment of neighbouring turntable views beyond "
                                   "the camera's noise (batloc.acquisition.view_gap; twin, 38 cases: 0-0.12 with "
                                   "the right calibration, 0.84-1.63 with the table axis 2 degrees and 5 mm off, "
                                   "0.20-0.42 at 0.5 degrees and 1 mm) (mm)")


@dataclass(frozen=True)
class GateInputs:
    """What the gates look at. Per-point arrays have one row per support point."""

    rigid_valid: bool
    rigid_inliers: int
    rigid_inlier_ratio: float
    certified: bool | None
    flip_margin: float | None
    rigid_rmse_mm: float
    fit_residual_mm: float | None
    coverage: float | None
    scan_explained: float | None
    displacement_mm: np.ndarray
    lateral_displacement_mm: np.ndarray
    sigma_mm: np.ndarray
    seen_points: np.ndarray
    ids: tuple[str, ...]
    fixture_hidden: np.ndarray | None = None
    contact_fraction: float = 0.0
    stack_periodicity: float = float("nan")
    rival_about_up: bool = False  # the closest rival is the pose turned about the up axis (same resting face)
    lateral_shift_mm: float = 0.0  # the deformation's mean motion of the whole model across the stack axis
    lateral_deformation_mm: float = 0.0  # its median bending across the axis, beyond a rigid motion
    stack_irregularity_mm: float = 0.0  # fitted motion along the stack off a steady growth (quality.stack_irregularity)
    stack_strain: float = 0.0  # largest strain along the stack over 20 mm or more (quality.stack_strain)
    section_tilt_deg: float = 0.0  # largest turn of the stack's sections against each other (quality.section_tilt)
    stack_length_mm: float = 0.0  # the reference's extent along its stack axis (scales the displacement limit)
    view_gap_mm: float = float("nan")  # neighbouring views' misalignment (acquisition.view_gap; NaN: one scan)


@dataclass(frozen=True)
class GateReport:
    """``ok`` is True when no module gate tripped; ``reasons`` has one sentence per tripped
    module gate; ``point_status`` / ``point_reasons`` give each point's verdict (one entry per
    support point); ``checks`` every gate's value, limit and outcome."""

    ok: bool
    reasons: tuple[str, ...]
    checks: dict
    point_status: tuple[str, ...] = ()
    point_reasons: tuple[tuple[str, ...], ...] = ()

    @property
    def status(self) -> str:
        """``rejected``, ``partial`` (some point not ok) or ``ok``."""
        if not self.ok:
            return "rejected"
        return "ok" if all(s == "ok" for s in self.point_status) else "partial"


def _ids(ids, mask, limit=5) -> str:
    bad = [ids[i] for i in np.flatnonzero(mask)]
    more = f" and {len(bad) - limit} more" if len(bad) > limit else ""
    return ", ".join(bad[:limit]) + more


def evaluate_gates(q: GateInputs, cfg: GateConfig) -> GateReport:
    """Apply every gate in ``cfg`` to ``q``; see :class:`GateConfig` for the thresholds."""
    reasons: list[str] = []
    checks: dict = {}

    def gate(name, value, limit, ok, sentence):
        checks[name] = {"value": value, "limit": limit, "ok": bool(ok)}
        if not ok:
            reasons.append(sentence)

    gate("rigid_valid", q.rigid_valid, True, q.rigid_valid,
         "The coarse registration found no consistent rigid pose.")
    gate("rigid_inliers", q.rigid_inliers, cfg.min_rigid_inliers, q.rigid_inliers >= cfg.min_rigid_inliers,
         f"Too few rigid inliers ({q.rigid_inliers} < {cfg.min_rigid_inliers}): the coarse pose is not supported "
         "by enough consistent feature matches.")
    gate("rigid_inlier_ratio", q.rigid_inlier_ratio, cfg.min_rigid_inlier_ratio,
         q.rigid_inlier_ratio >= cfg.min_rigid_inlier_ratio,
         f"Rigid inlier ratio {q.rigid_inlier_ratio:.3f} is below {cfg.min_rigid_inlier_ratio}.")
    if cfg.require_certificate:
        gate("certified", q.certified, True, bool(q.certified),
             "The rigid rotation was not certified optimal.")
    if q.flip_margin is not None:
        head = (f"The rigid pose is ambiguous: the module turned 180 degrees (its rival pose) fits almost as well "
                f"(margin {q.flip_margin:.3f} < {cfg.min_flip_margin})")
        gate("flip_margin", q.flip_margin, cfg.min_flip_margin, q.flip_margin >= cfg.min_flip_margin,
             head + ("; the rival turns it about the up axis on the same resting face (its two ends look alike), "
                     "which --reference-up does not resolve: load it so that a feature that tells the ends apart "
                     "faces the cameras, or stand it on an end." if q.rival_about_up else
                     "; if you know which way it stands, give --reference-up X,Y,Z (the reference direction that "
                     "points up)."))
    gate("rigid_rmse_mm", q.rigid_rmse_mm, cfg.max_rigid_rmse_mm, q.rigid_rmse_mm <= cfg.max_rigid_rmse_mm,
         f"The rigid pose does not fit the scan (RMS {q.rigid_rmse_mm:.2f} mm > {cfg.max_rigid_rmse_mm} mm).")
    if q.fit_residual_mm is not None:
        gate("fit_residual_mm", q.fit_residual_mm, cfg.max_fit_residual_mm,
             q.fit_residual_mm <= cfg.max_fit_residual_mm,
             f"The fitted model does not explain the scan (median residual {q.fit_residual_mm:.2f} mm > "
             f"{cfg.max_fit_residual_mm} mm).")
    if q.coverage is not None:
        gate("coverage", q.coverage, cfg.min_coverage, q.coverage >= cfg.min_coverage,
             f"Only {q.coverage:.0%} of the fitted model has scan points nearby (< {cfg.min_coverage:.0%}): "
             "the scan is partial or of another module.")
    if q.scan_explained is not None:
        gate("scan_explained", q.scan_explained, cfg.min_scan_explained, q.scan_explained >= cfg.min_scan_explained,
             f"Only {q.scan_explained:.0%} of the scan lies near the fitted model (< {cfg.min_scan_explained:.0%}): "
             "the scan shows something the reference does not have (another module type, clutter).")
    def per_point_max(name, values, limit, says):
        """A module gate on every support point's value (NaN fails); ``says`` ends 'Support point(s) X ...'."""
        v = np.asarray(values, float)
        bad = ~(v <= limit)
        top = (float(np.nanmax(v)) if not np.isnan(v).all() else float("nan")) if v.size else 0.0
        gate(name, top, limit, not bad.any(),
             f"Support point(s) {_ids(q.ids, bad)} {says}")

    d_limit = max(cfg.max_displacement_mm, cfg.max_stack_growth * q.stack_length_mm)
    per_point_max("max_displacement_mm", q.displacement_mm, d_limit,
                  f"moved more than the plausible {d_limit:.1f} mm (the larger of {cfg.max_displacement_mm} mm and "
                  f"{cfg.max_stack_growth:.0%} of the stack's {q.stack_length_mm:.0f} mm): another module type?")
    per_point_max("max_lateral_displacement_mm", q.lateral_displacement_mm, cfg.max_lateral_displacement_mm,
                  f"moved more than {cfg.max_lateral_displacement_mm} mm across the stack axis: the module is "
                  "wider or narrower than the reference (another module type?).")
    touched = q.contact_fraction > 0.0
    limit = cfg.max_stack_irregularity_mm if touched else cfg.max_stack_irregularity_free_mm
    gate("max_stack_irregularity_mm", q.stack_irregularity_mm, limit, q.stack_irregularity_mm <= limit,
         f"The fitted motion along the stack departs {q.stack_irregularity_mm:.1f} mm from a steady growth (> "
         f"{limit} mm): " + ("something touches the module without being declared and likely pulled the fit; give "
                              "the fixture with --fixture." if touched else "part of the stack is likely registered "
                              "a cell off; re-scan with every view."))
    gate("max_stack_strain", q.stack_strain, cfg.max_stack_strain, q.stack_strain <= cfg.max_stack_strain,
         f"The fit stretches or compresses part of the stack by {q.stack_strain:.0%} (> {cfg.max_stack_strain:.0%}; "
         "a cell's thickness changes by at most its tolerance): part of the stack is likely registered a cell off"
         + ("; something touches the module without being declared: give the fixture with --fixture." if touched
            else "; re-scan with every view."))
    gate("max_section_tilt_deg", q.section_tilt_deg, cfg.max_section_tilt_deg,
         q.section_tilt_deg <= cfg.max_section_tilt_deg,
         f"The fit turns cross-sections of the stack {q.section_tilt_deg:.1f} degrees against each other (> "
         f"{cfg.max_section_tilt_deg} degrees; cells swell evenly over their faces): part of the module was likely "
         "sheared where no view saw it; re-scan with every view.")
    gate("max_lateral_shift_mm", q.lateral_shift_mm, cfg.max_lateral_shift_mm,
         q.lateral_shift_mm <= cfg.max_lateral_shift_mm,
         f"The non-rigid fit moved the whole module {q.lateral_shift_mm:.1f} mm across the stack axis from the rigid "
         f"pose (> {cfg.max_lateral_shift_mm} mm): the scan does not pin it there (a face no view saw? missing "
         "views); re-scan with every view.")
    gate("max_lateral_deformation_mm", q.lateral_deformation_mm, cfg.max_lateral_deformation_mm,
         q.lateral_deformation_mm <= cfg.max_lateral_deformation_mm,
         f"The non-rigid fit bends the module {q.lateral_deformation_mm:.1f} mm across the stack axis beyond a rigid "
         f"motion (median over the model, > {cfg.max_lateral_deformation_mm} mm): cells swell along the stack and "
         "bulge only at their sides; something pulled the fit (a clamp or pallet not given: give it with --fixture) "
         "or the scan does not pin it (missing views: re-scan with every view).")
    if np.isfinite(q.stack_periodicity):  # NaN: the axis was given
        gate("stack_periodicity", q.stack_periodicity, cfg.min_stack_periodicity,
             q.stack_periodicity >= cfg.min_stack_periodicity,
             f"The stack axis could not be found from the reference (repetition score {q.stack_periodicity:.2f} < "
             f"{cfg.min_stack_periodicity}); give it: [reference.placement] stack_axis = [x, y, z] in a config file.")
    if np.isfinite(q.view_gap_mm):
        gate("view_gap_mm", q.view_gap_mm, cfg.max_view_gap_mm, q.view_gap_mm <= cfg.max_view_gap_mm,
             f"Neighbouring turntable views disagree by {q.view_gap_mm:.2f} mm beyond the camera's noise (> "
             f"{cfg.max_view_gap_mm} mm) where they see the same faces: the turntable calibration does not fit "
             "this cell; recalibrate it (batloc calibrate turntable).")
    gate("contact_fraction", q.contact_fraction, cfg.max_contact_fraction,
         q.contact_fraction <= cfg.max_contact_fraction,
         f"{q.contact_fraction:.0%} of the scan touches the module without being part of it (> "
         f"{cfg.max_contact_fraction:.0%}): more than a clamp; the scan shows something the reference does not have.")

    # ---- per point: ok / uncertain / unseen
    sig = np.asarray(q.sigma_mm, float)
    n = np.asarray(q.seen_points)
    hidden = np.zeros(len(n), bool) if q.fixture_hidden is None else np.asarray(q.fixture_hidden, bool)
    unseen = n < cfg.min_seen_points
    uncertain = ~(sig <= cfg.max_sigma_mm)
    status, why = [], []
    for i in range(len(n)):
        r: list[str] = []
        if unseen[i]:
            r.append(f"hidden by the fixture: {int(n[i])} scan points within {cfg.seen_radius_mm} mm"
                     if hidden[i] else
                     f"the scan saw nothing here: {int(n[i])} scan points within {cfg.seen_radius_mm} mm "
                     f"(< {cfg.min_seen_points})")
        if uncertain[i]:
            r.append(f"uncertain: 1-sigma {sig[i]:.2f} mm > {cfg.max_sigma_mm} mm")
        status.append("unseen" if unseen[i] else ("uncertain" if uncertain[i] else "ok"))
        why.append(tuple(r))
    checks["max_sigma_mm"] = {"value": float(np.nanmax(sig)) if sig.size and not np.isnan(sig).all() else 0.0,
                              "limit": cfg.max_sigma_mm, "ok": bool(not uncertain.any()), "level": "point"}
    checks["min_seen_points"] = {"value": int(n.min()) if n.size else 0, "limit": cfg.min_seen_points,
                                 "ok": bool(not unseen.any()), "level": "point"}
    return GateReport(not reasons, tuple(reasons), checks, tuple(status), tuple(why))
