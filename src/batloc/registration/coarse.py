"""The coarse (rigid) registration stage: FPFH features -> TEASER++ -> flip check -> ICP.

:func:`coarse_register` finds ``reference_to_camera``, the rigid pose of the reference model
(CAD sampling or reference scan, reference frame) in the merged scan (camera frame, mm).

A battery module is a near-symmetric box: a 180 degree turn about its up axis fits most of
its surface, and only terminals, busbars and seams tell the ends apart. Therefore:

- the reference frame is arbitrary, so the search runs under each **resting orientation**
  of the reference (``placements``: a reference up direction and the reference points seen
  when it is up, :class:`batloc.reference.ReferenceModel`). With ``restrict_upright`` and
  ``up_camera`` (the turntable axis in the camera frame) each search is restricted to yaw
  about the up axis plus a tilt of at most ``max_tilt_deg``;
- TEASER++ runs once per resting orientation, on the correspondences of the points that
  orientation shows; the ``n_top_placements`` best (pre-scored) get ``n_hypotheses - 1``
  more runs, each without the previous max clique (a stack of identical cells can make a
  wrong clique the largest). Each pose and its symmetric rivals (180 degrees about the up
  axis through the model centre, and, in a full SO(3) search, about its other two axes) are
  pre-scored, the best ``max_refined`` refined by ICP and scored by their fitness (fraction of
  the reference points their orientation shows that have a scan point within
  ``fit_threshold_factor`` voxels); the best one wins, and
  ``flip_margin = 1 - rival_fitness / fitness`` (rival: the best candidate that ended at a
  different pose, under the same orientation or another) says how distinct it is
  (0: ambiguous).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from functools import partial
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .._threads import kd_query, kd_tree
from ..transforms import apply, rotation_angle_deg, rotation_error_deg, unit, unit_vector
from ..types import Cloud
from .features import FeatureConfig, Features, compute_features, match_features
from .teaser import Certificate, RotationPrior, TeaserConfig, TeaserResult, teaser_register

log = logging.getLogger(__name__)

__all__ = ["CoarseConfig", "CoarseResult", "Rival", "coarse_register"]


class CoarseConfig(BaseModel):
    """Settings of :func:`coarse_register`: FPFH matching, TEASER++ hypotheses, ICP, and the
    symmetry checks that choose between a pose and its upside-down / end-for-end rivals.

    Each field's meaning and unit is its ``Field(description=...)`` (``CoarseConfig.model_fields``);
    lengths are in mm, or in voxels of ``features.voxel_mm`` where the name ends in ``_factor``.
    ``teaser.noise_bound`` and ``teaser.rotation_prior`` are set by this stage, and a value
    given for them is refused.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    features: FeatureConfig = Field(FeatureConfig(), description="downsampling, normals, FPFH and matching")
    noise_bound_factor: float = Field(1.0, gt=0.0, description="TEASER++ noise bound (voxels): two samplings "
                                      "of one surface point lie up to about a voxel apart")
    teaser: TeaserConfig = Field(TeaserConfig(clique="exact", clique_time_limit_s=5.0, clique_max_steps=200_000),
                                 description="TEASER++ solver settings; its noise_bound and rotation_prior "
                                 "are set by this stage (a value given for them is refused). The clique search "
                                 "is bounded by steps (200000, about 0.4 s; twin cases need 200-22000), the "
                                 "wall clock only as a backstop: a 0.25 s clock, which the first search of a "
                                 "process spends partly loading its compiled code, stopped it early under load "
                                 "and made the pose depend on the machine's load")
    restrict_upright: bool = Field(True, description="with up_camera given (the table's up, from the "
                                   "calibration): search yaw about it plus a small tilt only")
    max_tilt_deg: float = Field(10.0, ge=0.0, le=90.0, description="tilt allowed in the upright search (degrees)")
    refine: Literal["point_to_plane", "point_to_point", "none"] = Field(
        "point_to_plane", description="ICP refinement of each candidate pose")
    refine_distance_factor: float = Field(2.0, gt=0.0, description="ICP correspondence distance (voxels)")
    refine_iterations: int = Field(20, ge=1, description="ICP iterations per candidate (count)")
    flip_check: bool = Field(True, description="score the symmetric rivals and keep the best candidate")
    fit_threshold_factor: float = Field(0.5, gt=0.0, description="distance within which a reference point "
                                        "counts as fitted (voxels)")
    n_top_placements: int = Field(3, ge=1, description="resting orientations that get the further hypotheses "
                                  "(count)")
    all_placements_below: float = Field(0.5, ge=0.0, le=1.0, description="when no resting orientation's best "
                                        "candidate fits this fraction of the reference features (at the fit "
                                        "threshold, before ICP), every orientation gets the further hypotheses, "
                                        "not only the n_top_placements best (fraction; held-out campaign 3131: "
                                        "three modules whose first runs all failed reached 0.24-0.26, good cases "
                                        "0.81-0.84)")
    n_hypotheses: int = Field(3, ge=1, description="TEASER++ runs (count): after the first, each drops the "
                              "previous max clique, so that a wrong clique made by a repeated structure "
                              "(identical cells) cannot hide the right one")
    rival_orientation_pre_fraction: float = Field(0.7, ge=0.0, le=1.0, description="the best candidate of every "
                                                  "other resting orientation whose pre-score reaches this fraction "
                                                  "of the best is refined and checked as a rival (fraction)")
    max_refined: int = Field(3, ge=1, description="candidates refined by ICP (count): the best pre-scored one "
                             "(fitness at the ICP distance) and the next best at distinct poses, so that its "
                             "flip rival is scored too")
    asymmetry_check: bool = Field(True, description="check the best pose against each distinct rival in another "
                                  "resting orientation on the full-resolution reference points where the two "
                                  "poses differ (asymmetry_scores): only small features (busbars, terminal "
                                  "blocks) tell a nearly symmetric module's ends apart; a rival not clearly "
                                  "worse there makes the pose ambiguous")
    deformed_check_below: float = Field(0.15, ge=0.0, le=1.0, description="chosen pose's margin (fraction) below "
                                        "which the pipeline fits the deformation under it and its rival and "
                                        "checks again on the deformed models")
    deformed_telling_mm: float = Field(2.5, gt=0.0, description="on the deformed models, the smallest "
                                       "difference between the two poses' surfaces that tells them apart (mm); "
                                       "smaller ones are within what BCPD++ bends")
    deformed_min_margin: float = Field(0.3, ge=0.0, le=1.0, description="least difference between the two "
                                       "poses' fractions of explained telling points for the deformed check "
                                       "to decide (fraction); closer is ambiguous (margin 0)")
    deformed_sure_fraction: float = Field(0.9, ge=0.0, le=1.0, description="a pose that explains at least this "
                                          "fraction of its telling points on the deformed models also wins a pair "
                                          "by leaving deformed_min_ratio times fewer unexplained than the other "
                                          "(fraction)")
    deformed_min_ratio: float = Field(2.0, ge=1.0, description="with deformed_sure_fraction, how many times more "
                                      "of its telling points the other pose leaves unexplained (ratio)")
    deformed_min_telling: int = Field(100, ge=20, description="fewer telling points than this on either pose of a "
                                      "pair decide nothing on the deformed models (count): a smooth field fits "
                                      "features that small either way")
    deformed_ratio_min_telling: int = Field(1000, ge=0, description="the deformed_min_ratio test decides a pair "
                                            "only with at least this many telling points on each pose (count); "
                                            "fewer need deformed_min_margin")
    max_deformed_rivals: int = Field(4, ge=1, description="rivals (closest first) that the deformed check fits "
                                     "the deformation under (count)")
    deformed_rivals: Literal["other_orientations", "turned", "all"] = Field(
        "turned", description="which rivals the deformed check decides: those in another resting "
        "orientation (upside down, end for end); also those on the chosen face turned at least "
        "deformed_min_turn_deg about the up axis (turned); or every rival (all)")
    deformed_min_turn_deg: float = Field(90.0, ge=0.0, le=180.0, description="with deformed_rivals = turned, the "
                                         "least rotation between the chosen pose and a rival on its face for the "
                                         "deformed check to decide between them (degrees)")
    slide_check: bool = Field(True, description="rivals on the chosen face that differ from it by a slide "
                              "along the stack axis (a stack swollen by millimetres fits rigidly against either "
                              "end) are fitted too; where their support points end up within slide_agree_mm of "
                              "the chosen pose's they are the same answer, not a rival, and the difference goes "
                              "into each point's sigma")
    slide_max_turn_deg: float = Field(3.0, ge=0.0, description="a slide turns the module at most this much "
                                      "(degrees) ...")
    slide_max_across_mm: float = Field(3.0, ge=0.0, description="... moves its centre at most this far across "
                                       "the stack axis (mm) ...")
    slide_max_stack_fraction: float = Field(0.15, ge=0.0, description="... and along it at most this fraction of "
                                            "the stack's length (the cells' tolerance)")
    slide_agree_mm: float = Field(1.5, gt=0.0, description="the most any support point may move between the fits "
                                  "from the chosen pose and from a slide of it for the two to be one answer (mm)")
    same_answer_mm: float = Field(3.0, gt=0.0, description="two rivals of the deformed check whose smooth fields "
                                  "put every support point within this of each other are one answer (mm): a pose "
                                  "that beats one beats the other (different answers are a cell pitch or more "
                                  "apart)")
    max_slide_rivals: int = Field(1, ge=0, description="slides (closest first) fitted to check that they agree "
                                  "(count)")
    asymmetry_mm: float = Field(1.5, gt=0.0, description="a reference point belongs to the difference between "
                                "two poses when, under one, it lies farther than this from the other's surface "
                                "(mm)")
    asymmetry_fit_mm: float = Field(0.7, gt=0.0, description="such a point is explained by the scan when a scan "
                                    "point lies within this of it along the scan normal (mm)")
    asymmetry_radius_mm: float = Field(3.0, gt=0.0, description="... and within this radius of it (mm)")
    inlier_stack_growth: float = Field(0.15, ge=0.0, description="a feature correspondence supports a pose "
                                       "(CoarseResult.n_inliers) when within the noise bound across the stack axis "
                                       "and, along it, within the noise bound plus this fraction of its distance "
                                       "from the stack's middle (a stack 30 mm longer than drawn puts its end "
                                       "features 15 mm off the rigid pose; cells' tolerance is +-15 %)")
    rival_min_angle_deg: float = Field(5.0, gt=0.0, description="a candidate is a rival of the chosen pose only "
                                       "when it ended more than this angle away (degrees) ...")
    rival_min_shift_factor: float = Field(2.0, gt=0.0, description="... or more than this shift away (voxels); "
                                          "several hypotheses may converge to one pose")

    @model_validator(mode="after")
    def _teaser_fields_this_stage_sets(self):
        """``teaser.noise_bound`` and ``teaser.rotation_prior`` are set by this stage (from the
        voxel and the resting orientations): a value given for them would be ignored, so refuse it."""
        base = TeaserConfig()
        if self.teaser.noise_bound != base.noise_bound:
            raise ValueError("coarse.teaser.noise_bound is set by the coarse stage; set coarse.noise_bound_factor "
                             "(in voxels) instead")
        if self.teaser.rotation_prior is not None:
            raise ValueError("coarse.teaser.rotation_prior is set by the coarse stage from the resting orientations; "
                             "give reference.placement.reference_up instead")
        return self


@dataclass(frozen=True)
class Rival:
    """A distinct pose the coarse stage scored against the chosen one.

    Attributes
    ----------
    transform : ndarray, shape (4, 4)
        Its rigid pose, ``p_camera = T @ p_reference`` (mm).
    placement : int
        Its resting orientation.
    name : str
        Its candidate name (as :attr:`CoarseResult.chosen`).
    margin : float
        How much better the chosen pose fits: ``1 - fitness / chosen fitness``, and, for a rival
        in another resting orientation, at most the asymmetry check's difference.
    n_inliers : int
        Feature correspondences consistent with this pose (as :attr:`CoarseResult.n_inliers`).
    """

    transform: np.ndarray
    placement: int
    name: str
    margin: float
    n_inliers: int = 0


@dataclass(frozen=True)
class CoarseResult:
    """Result of :func:`coarse_register` (same fields whatever the settings).

    Attributes
    ----------
    reference_to_camera : ndarray, shape (4, 4)
        Rigid pose, ``p_camera = T @ p_reference`` (mm).
    valid : bool
        TEASER++ found a consistent set (clique >= 3) and the pose is rigid.
    n_correspondences : int
        Putative FPFH correspondences given to TEASER++.
    n_inliers : int
        Feature correspondences that support the final pose: those within TEASER++'s noise bound
        of their scan feature once the reference feature is posed (along the stack axis, plus
        ``inlier_stack_growth`` of the feature's distance from the stack's middle), or, when the pose is a TEASER++
        run's own (no flip or turn), that run's inliers where they are more. Not the inliers of the
        run a flipped or turned pose came from (placed upside down, then turned over): those do not
        support it at all (a correct pose reported 0 inliers so, and was refused).
    inlier_ratio : float
        ``n_inliers / n_correspondences``.
    max_clique_size : int
    certificate : Certificate or None
    fitness : float
        Fraction of downsampled reference points with a scan point within the fit threshold.
    fit_rmse_mm : float
        RMS distance of those fitted points.
    flip_margin : float
        In [0, 1] (1 when no rival was scored): how much better the chosen pose fits than its
        best symmetric rival. With the asymmetry check, ``asymmetry_margin``; without,
        ``1 - rival_fitness / fitness``. Near 0: ambiguous.
    rival_fitness : float
        Fitness of the best rival (NaN when none was scored).
    chosen : str
        Which candidate won: ``"p0:teaser"`` (resting orientation 0, first hypothesis),
        ``"p0:teaser_2"``, ..., possibly with a flip suffix (e.g. ``"p2:teaser+flip_up"``).
    placement : int
        Index of the resting orientation that won.
    reference_up : ndarray, shape (3,)
        The reference direction registered onto ``up_camera`` (unit; the winning orientation's
        up, tilt included); without ``up_camera``, that orientation's nominal up.
    placement_fitness : tuple of float
        Best pre-score under each resting orientation (diagnostics).
    asymmetry_margin : float
        How much better the chosen pose explains the scan than its closest rival in another
        resting orientation, on the points where the two differ (difference of explained
        fractions, 0 when the rival explains them as well or better; NaN when not checked).
    rivals : tuple of Rival
        Every distinct rival pose that was refined and scored, closest first (smallest
        ``margin``), for a finer check after the non-rigid fit.
    teaser : TeaserResult
        The TEASER++ result of the chosen hypothesis (its inliers index the correspondences
        given to that run).
    timings : dict of str to float
        Seconds: ``features``, ``matching``, ``teaser``, ``refine``, ``total``.
    """

    reference_to_camera: np.ndarray
    valid: bool
    n_correspondences: int
    n_inliers: int
    inlier_ratio: float
    max_clique_size: int
    certificate: Certificate | None
    fitness: float
    fit_rmse_mm: float
    flip_margin: float
    rival_fitness: float
    chosen: str
    teaser: TeaserResult
    placement: int = 0
    reference_up: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    placement_fitness: tuple = ()
    asymmetry_margin: float = float("nan")
    rivals: tuple[Rival, ...] = ()
    timings: dict = field(default_factory=dict)

    def decided_on_deformed(self, rival: Rival, config: CoarseConfig) -> bool:
        """Whether the check on the deformed models decides between the chosen pose and ``rival``
        (``config.deformed_rivals``): one in another resting orientation always; one on the chosen
        face when turned by at least ``config.deformed_min_turn_deg`` (``"turned"``) or always
        (``"all"``)."""
        if config.deformed_rivals == "all" or rival.placement != self.placement:
            return True
        return (config.deformed_rivals == "turned"
                and rotation_error_deg(rival.transform, self.reference_to_camera) >= config.deformed_min_turn_deg)

    def needs_deformed_decision(self, config: CoarseConfig) -> bool:
        """Whether the placement is decided on the deformed models: the margin is below
        ``config.deformed_check_below`` and some rival is to be fitted (:meth:`deformed_check_rivals`)."""
        return self.flip_margin < config.deformed_check_below and bool(self.deformed_check_rivals(config))

    def slide_rivals(self, config: CoarseConfig, stack_axis: np.ndarray, centre: np.ndarray,
                     stack_length_mm: float) -> list[Rival]:
        """The rivals on the chosen face that are the chosen pose slid along the stack axis
        (``config.slide_*``; closest first, at most ``config.max_slide_rivals``), below
        ``config.deformed_check_below``. ``stack_axis`` (3,) and ``centre`` (3,): the reference's
        stack axis and a point in its middle (reference frame, mm); ``stack_length_mm``: its length.

        A swollen stack fits rigidly almost as well against either of its ends: two poses a few
        millimetres apart along the stack that the deform stage may bring onto one answer
        (:func:`batloc.registration.decide.decide_on_deformed`'s ``agreed``)."""
        if not config.slide_check:
            return []
        T = np.asarray(self.reference_to_camera, float)
        axis = unit(T[:3, :3] @ np.asarray(stack_axis, float))
        c = T[:3, :3] @ np.asarray(centre, float) + T[:3, 3]
        out = []
        for r in self.rivals:
            if r.placement != self.placement or r.margin >= config.deformed_check_below:
                continue
            D = np.asarray(r.transform, float) @ np.linalg.inv(T)
            d = D[:3, :3] @ c + D[:3, 3] - c
            along = float(d @ axis)
            if (rotation_angle_deg(D) <= config.slide_max_turn_deg
                    and np.linalg.norm(d - along * axis) <= config.slide_max_across_mm
                    and abs(along) <= config.slide_max_stack_fraction * stack_length_mm):
                out.append(r)
        return out[: config.max_slide_rivals]

    def deformed_check_rivals(self, config: CoarseConfig) -> list[Rival]:
        """The rivals that the check on the deformed models fits the deformation under (closest
        first): those it decides (:meth:`decided_on_deformed`) below ``config.deformed_check_below``;
        at most ``config.max_deformed_rivals``."""
        close = [r for r in self.rivals
                 if self.decided_on_deformed(r, config) and r.margin < config.deformed_check_below]
        return close[: config.max_deformed_rivals]


def _flip(axis: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """4x4 rotation by 180 degrees about ``axis`` through ``centre`` (reference frame)."""
    R = 2.0 * np.outer(axis, axis) - np.eye(3)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = centre - R @ centre
    return T


def _horizontal_axes(points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The two principal axes of ``points`` (M, 3) across ``up`` (unit): (2, 3), the module's own
    horizontal axes, about which it turns over onto its opposite face."""
    P = points - points.mean(axis=0)
    P = P - np.outer(P @ up, up)
    w, V = np.linalg.eigh(P.T @ P)
    return V[:, np.argsort(w)[::-1][:2]].T


def _distinct(T1: np.ndarray, T2: np.ndarray, cfg: CoarseConfig, voxel: float) -> bool:
    """True when two poses differ by more than the rival thresholds (angle or shift)."""
    D = np.linalg.inv(T1) @ T2
    ang = rotation_angle_deg(D)
    return bool(ang > cfg.rival_min_angle_deg or np.linalg.norm(D[:3, 3]) > cfg.rival_min_shift_factor * voxel)


def _to_o3d(points: np.ndarray, normals: np.ndarray | None = None):
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(normals)
    return pcd


def _score(tree, ref_pts: np.ndarray, T: np.ndarray, thr: float) -> tuple[float, float]:
    d, _ = kd_query(tree, apply(T, ref_pts), 1, thr)
    ok = np.isfinite(d)
    fit = float(ok.mean())
    rmse = float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("nan")
    return fit, rmse


def _refine(src_pcd, dst_pcd, T: np.ndarray, cfg: CoarseConfig, voxel: float) -> np.ndarray:
    """ICP (point-to-plane or point-to-point) from ``T``, in NumPy so that it is deterministic
    (Open3D's parallel ICP changes the last digits from run to run).

    Correspondences: each source point's nearest destination point within
    ``refine_distance_factor * voxel``; stops after ``refine_iterations`` or when the update is
    below 1e-9 (rad / mm).
    """

    from ..transforms import make_transform, project_to_so3

    if cfg.refine == "none":
        return T
    src = np.asarray(src_pcd.points, dtype=float)
    dst = np.asarray(dst_pcd.points, dtype=float)
    dst_n = np.asarray(dst_pcd.normals, dtype=float) if dst_pcd.has_normals() else None
    plane = cfg.refine == "point_to_plane" and dst_n is not None
    tree = kd_tree(dst)
    T = np.asarray(T, dtype=float).copy()
    max_d = cfg.refine_distance_factor * voxel
    for _ in range(cfg.refine_iterations):
        P = apply(T, src)
        d, j = kd_query(tree, P, 1, max_d)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        p, q = P[ok], dst[j[ok]]
        if plane:
            n = dst_n[j[ok]]
            A = np.hstack([np.cross(p, n), n])           # d/d(omega, t) of (R p + t - q) . n
            r = np.einsum("ij,ij->i", q - p, n)
            x = np.linalg.solve(A.T @ A + 1e-9 * np.eye(6), A.T @ r)
            w, t = x[:3], x[3:]
            W = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
            dR = project_to_so3(np.eye(3) + W + 0.5 * W @ W)
        else:
            pc, qc = p.mean(0), q.mean(0)
            dR = project_to_so3((q - qc).T @ (p - pc))
            t = qc - dR @ pc
            w = np.zeros(3) if np.allclose(dR, np.eye(3)) else \
                np.array([np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))])
        T = make_transform(dR, t) @ T
        if np.linalg.norm(w) < 1e-9 and np.linalg.norm(t) < 1e-9:
            break
    return T


def _self_icp(P: np.ndarray, S: np.ndarray, iterations: int = 15, max_d: float = 8.0, tree=None) -> np.ndarray:
    """Refine ``S`` (4x4, reference to reference) so that ``S P`` lies on ``P`` (point to point);
    ``tree``: a KD-tree over ``P`` where the caller has one."""

    from ..transforms import kabsch

    tree = kd_tree(P) if tree is None else tree
    S = np.asarray(S, float).copy()
    for _ in range(iterations):
        Q = apply(S, P)
        d, j = kd_query(tree, Q, 1, max_d)
        ok = np.isfinite(d)
        if ok.sum() < 10:
            break
        D = kabsch(Q[ok], P[j[ok]])
        S = D @ S
        if np.linalg.norm(D[:3, 3]) < 1e-4:
            break
    return S


@dataclass(frozen=True)
class ReferenceTrees:
    """The KD-trees :func:`asymmetry_scores` queries on one reference point set: over all of it,
    and over the (at most about 20,000) points its self-ICP uses. They depend on the points
    alone, so a caller scoring several pairs of poses builds them once (:meth:`of`)."""

    tree: object
    icp_points: np.ndarray
    icp_tree: object

    @classmethod
    def of(cls, ref: np.ndarray) -> ReferenceTrees:

        sub = ref[:: max(1, len(ref) // 20000)]
        return cls(kd_tree(ref), sub, kd_tree(sub))


def asymmetry_scores(ref: np.ndarray, vis_a: np.ndarray, vis_b: np.ndarray, S: np.ndarray, pose_a, pose_b,
                     scan_pts: np.ndarray, scan_normals: np.ndarray | None, scan_tree, cfg: CoarseConfig,
                     min_mm: float | None = None, *, ref_trees: ReferenceTrees | None = None
                     ) -> tuple[float, float, int]:
    """How well each of two poses explains the scan where the two poses differ.

    ``S = T_a^-1 T_b`` maps the reference onto itself up to the module's asymmetric features (a
    near-symmetry: upside down, end for end); refined by ICP of the reference onto itself, it
    separates the reference points that ``S`` does not map onto the surface (the features that
    tell the two poses apart) from the rigid offset between the poses (which a deformed scan
    gives both). Each pose is then scored on its own such points.

    Parameters
    ----------
    ref : ndarray, shape (M, 3)
        Full-resolution reference points (reference frame).
    vis_a, vis_b : ndarray of bool, shape (M,)
        Those seen under each pose's resting orientation.
    S : ndarray, shape (4, 4)
        ``inv(T_a) @ T_b`` of the two rigid poses (reference to reference).
    pose_a, pose_b : callable
        (K, 3) reference points -> (K, 3) camera points: the rigid poses, or the rigid poses
        followed by each one's fitted deformation.
    scan_pts, scan_normals : ndarray, shape (N, 3)
        The scan (camera frame) and its normals (or None: plain distance).
    scan_tree : cKDTree over ``scan_pts``
    cfg : CoarseConfig
    min_mm : float, optional
        Smallest difference (mm) that counts as telling; default ``cfg.asymmetry_mm``.
    ref_trees : ReferenceTrees, optional
        ``ReferenceTrees.of(ref)``, built once by a caller that scores several pairs on the same
        ``ref`` (built here otherwise).

    Returns
    -------
    score_a, score_b : float
        Fraction of each pose's telling points explained by the scan (NaN with fewer than 20).
    n_diff : int
        Telling points of both poses together.
    """

    Da, Db = telling_points(ref, vis_a, vis_b, S, cfg, min_mm, ref_trees=ref_trees)
    return (explained_fraction(Da, pose_a, scan_pts, scan_normals, scan_tree, cfg),
            explained_fraction(Db, pose_b, scan_pts, scan_normals, scan_tree, cfg), int(len(Da) + len(Db)))


def telling_points(ref: np.ndarray, vis_a: np.ndarray, vis_b: np.ndarray, S: np.ndarray, cfg: CoarseConfig,
                   min_mm: float | None = None, *, ref_trees: ReferenceTrees | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The reference points that tell two rigid poses apart: :func:`asymmetry_scores`' first
    half, which needs the poses alone (``S``), not the scan nor any fit; the arguments are its.

    Returns
    -------
    Da, Db : ndarray, shape (Ka, 3) and (Kb, 3)
        Reference points (reference frame) seen under pose a's (b's) orientation that ``S``
        does not map onto the surface by ``min_mm`` (a's), or onto which no point maps (b's).
    """
    trees = ReferenceTrees.of(ref) if ref_trees is None else ref_trees
    if trees.tree.n != len(ref):
        raise ValueError(f"ref_trees were built on {trees.tree.n} points, ref has {len(ref)}")
    S = _self_icp(trees.icp_points, S, tree=trees.icp_tree)
    S_ref = apply(S, ref)
    d_b, _ = kd_query(trees.tree, S_ref)    # q whose image S q is off the surface
    d_a, _ = kd_query(kd_tree(S_ref), ref)  # p that no S q covers
    lim = cfg.asymmetry_mm if min_mm is None else float(min_mm)
    return ref[(d_a > lim) & vis_a], ref[(d_b > lim) & vis_b]


def explained_fraction(P: np.ndarray, pose, scan_pts: np.ndarray, scan_normals: np.ndarray | None, scan_tree,
                       cfg: CoarseConfig) -> float:
    """Fraction of the telling points ``P`` (K, 3; reference frame) that the scan explains once
    placed by ``pose`` (callable, reference -> camera points): a scan point within
    ``cfg.asymmetry_radius_mm`` whose tangent plane (its normal's; plain distance without
    normals) lies within ``cfg.asymmetry_fit_mm``. NaN with fewer than 20 points."""
    if len(P) < 20:
        return float("nan")
    P = np.asarray(pose(P), float)
    d, j = kd_query(scan_tree, P, 1, cfg.asymmetry_radius_mm)
    ok = np.isfinite(d)
    good = np.zeros(len(P), bool)
    if scan_normals is not None:
        jj = j[ok]
        good[ok] = np.abs(np.einsum("ij,ij->i", P[ok] - scan_pts[jj], scan_normals[jj])) < cfg.asymmetry_fit_mm
    else:
        good[ok] = d[ok] < cfg.asymmetry_fit_mm
    return float(good.mean())


def coarse_register(reference: Cloud, scan: Cloud, config: CoarseConfig | None = None,
                    up_camera: np.ndarray | None = None, *,
                    placements: list[tuple[np.ndarray, np.ndarray]] | None = None,
                    reference_features: Features | None = None, scan_tree=None) -> CoarseResult:
    """Rigid pose of the reference in the scan: FPFH + TEASER++ (+ resting orientations, flip
    check and ICP).

    Parameters
    ----------
    reference : Cloud
        Reference cloud (reference frame, mm): a CAD sampling or a scan.
    scan : Cloud
        Merged scan (camera frame at table angle 0, mm).
    config : CoarseConfig, optional
    up_camera : ndarray, shape (3,), optional
        The turntable's up axis in the camera frame (``object_to_camera[:3, 2]``); with
        ``config.restrict_upright`` it restricts each search to upright poses.
    placements : list of (up (3,), visible (N,) bool), optional
        The resting orientations to search: the reference direction that points up and which
        of ``reference``'s points are seen so (:class:`batloc.reference.ReferenceModel`).
        Default: a :class:`~batloc.reference.ReferenceModel`'s own, else its convex hull's with
        every point visible.
    reference_features : Features, optional
        Precomputed :func:`~batloc.registration.features.compute_features` of ``reference``
        with ``config.features`` (saves their time when one reference meets many scans).
    scan_tree : scipy.spatial.cKDTree, optional
        A tree over ``scan.points`` already built (the full-resolution check uses it).

    Returns
    -------
    CoarseResult
    """
    from scipy.spatial import cKDTree

    cfg = config if config is not None else CoarseConfig()
    fcfg = cfg.features
    voxel = fcfg.voxel_mm
    from ..reference import ReferenceModel

    is_model = isinstance(reference, ReferenceModel)
    if placements is None:
        if is_model and reference.visible is not None:
            placements = [(c.up, reference.visible[k]) for k, c in enumerate(reference.candidates)]
        else:
            from ..placement import resting_candidates

            placements = [(c.up, np.ones(len(reference), bool)) for c in resting_candidates(reference.points)]
    t0 = time.perf_counter()
    f_ref = reference_features if reference_features is not None else compute_features(reference, fcfg)
    f_scan = compute_features(scan, fcfg)
    t1 = time.perf_counter()
    corr = match_features(f_ref, f_scan, fcfg)
    t2 = time.perf_counter()
    # which feature points each orientation shows (features are on a voxel grid of the reference)
    ref_tree = reference.tree if is_model else cKDTree(np.asarray(reference.points))  # a model has one built
    nearest = ref_tree.query(f_ref.points, k=1)[1]
    vis_f = [np.asarray(m, bool)[nearest] for _, m in placements]
    ups = [unit_vector(u, "reference up") for u, _ in placements]
    upright = cfg.restrict_upright and up_camera is not None
    up_cam = unit_vector(up_camera, "up_camera") if up_camera is not None else None
    src_all = f_ref.points[corr.src_idx]
    dst_all = f_scan.points[corr.dst_idx]

    tree = kd_tree(f_scan.points)
    thr = cfg.fit_threshold_factor * voxel
    pre_thr = cfg.refine_distance_factor * voxel
    centre = f_ref.points.mean(axis=0)

    def tcfg_for(up_ref):
        prior = None
        if upright:
            prior = RotationPrior(axis_src=tuple(up_ref), axis_dst=tuple(up_cam), max_angle_deg=cfg.max_tilt_deg)
        return cfg.teaser.model_copy(update={"noise_bound": cfg.noise_bound_factor * voxel, "rotation_prior": prior})

    def flips(up_ref):
        axes = [("flip_up", up_ref)]
        if not upright:
            e = np.eye(3)
            others = e[np.argsort(np.abs(e @ up_ref))[:2]]
            others = [o - (o @ up_ref) * up_ref for o in others]
            axes += [(f"flip_{k}", unit(o)) for k, o in zip("ab", others)]
        return axes

    hyps: dict[str, TeaserResult] = {}
    candidates: list[tuple[str, int, np.ndarray]] = []  # (name, placement, T)

    def turned_over(k: int, T: np.ndarray) -> list:
        """``(axis name, j, pose)``: the pose ``T`` of orientation ``k`` turned upside down about
        each of the module's own horizontal axes, into the opposite orientation ``j`` (an upright
        search with such an orientation only; else none)."""
        j = int(np.argmax([u @ -ups[k] for u in ups]))
        if not (upright and j != k and ups[j] @ -ups[k] > 0.95):
            return []
        return [(fn, j, T @ _flip(o, centre)) for fn, o in zip("ab", _horizontal_axes(f_ref.points, ups[k]))]

    def add(k: int, name: str, hres: TeaserResult):
        hyps[f"p{k}:{name}"] = hres
        if not hres.valid:
            return
        candidates.append((f"p{k}:{name}", k, hres.transform))
        if cfg.flip_check:
            candidates.extend((f"p{k}:{name}+{fn}", k, hres.transform @ _flip(ax, centre)) for fn, ax in flips(ups[k]))
            # the same pose turned upside down, in the opposite resting orientation: its own TEASER++
            # run may have failed, and then no rival from there would be scored at all
            candidates.extend((f"p{j}:from_p{k}:{name}+turn_{fn}", j, T) for fn, j, T in turned_over(k, hres.transform))

    first: dict[int, tuple[TeaserResult, np.ndarray]] = {}  # orientation -> its first run, its correspondences
    for k in range(len(placements)):
        idx = np.flatnonzero(vis_f[k][corr.src_idx])
        if len(idx) < 3:
            continue
        first[k] = (teaser_register(src_all[idx], dst_all[idx], tcfg_for(ups[k])), idx)
        add(k, "teaser", first[k][0])
        if not upright:  # one unconstrained search sees every orientation
            break
    if not first:
        first[0] = (teaser_register(src_all, dst_all, tcfg_for(ups[0])), np.arange(len(corr)))
        add(0, "teaser", first[0][0])
    tres = max((r for r, _ in first.values()), key=lambda r: (r.valid, r.max_clique_size))

    def pre_score(c, thr_=pre_thr):
        return _score(tree, f_ref.points[vis_f[c[1]]], c[2], thr_)[0]

    # orientations ranked by their best candidate's fit at the tight threshold (at the loose one a
    # box fits upside down as well as upright)
    pre_by_k = np.zeros(len(placements))
    for c in candidates:
        pre_by_k[c[1]] = max(pre_by_k[c[1]], pre_score(c, thr))
    log.debug("coarse: best tight pre-score per orientation %s", np.round(pre_by_k, 3).tolist())
    # further hypotheses for the best orientations: TEASER++ again without the previous cliques
    # (a repeated structure, e.g. a stack of identical cells, can make a wrong clique the largest)
    # (every orientation when none fits well: the first runs all failed, and the right one may be
    # among the improbable, a stack standing on its end)
    n_top = cfg.n_top_placements if pre_by_k.max() >= cfg.all_placements_below else len(placements)
    for k in [int(k) for k in np.argsort(-pre_by_k)[:n_top]]:
        if k not in first:
            continue
        prev, idx = first[k]
        left = np.ones(len(idx), dtype=bool)
        for h in range(1, cfg.n_hypotheses):
            if not prev.valid:
                break
            sel = np.flatnonzero(left)
            left[sel[prev.max_clique]] = False
            sel = np.flatnonzero(left)
            if len(sel) < 3:
                break
            prev = teaser_register(src_all[idx[sel]], dst_all[idx[sel]], tcfg_for(ups[k]))
            add(k, f"teaser_{h + 1}", prev)
    t3 = time.perf_counter()

    dst_pcd = _to_o3d(f_scan.points, f_scan.normals)
    if not candidates:
        candidates = [("p0:teaser", 0, tres.transform)]
    # cheap pre-score (loose threshold) of every candidate, ICP on the best few
    pre = sorted(((pre_score(c), i) for i, c in enumerate(candidates)), key=lambda x: (-x[0], x[1]))
    # refine the best candidate and the best ones at poses distinct from those kept (so the
    # flip rival is always refined and scored, not a near-copy of the best)
    log.debug("coarse: pre-scores %s", [(candidates[i][0], round(sc, 3)) for sc, i in pre[:12]])
    keep = [pre[0][1]]
    for _, i in pre[1:]:
        if len(keep) >= cfg.max_refined:
            break
        if all(_distinct(candidates[i][2], candidates[j][2], cfg, voxel) for j in keep):
            keep.append(i)
    best_pre = pre[0][0]
    k_top = candidates[pre[0][1]][1]

    def keep_rivals(orientations, per_orientation: int):
        """Keep, per orientation in ``orientations``, the best ``per_orientation`` candidates that
        pre-score close to the best and are distinct from those kept."""
        taken: dict[int, int] = {}
        for sc, i in pre:
            k = candidates[i][1]
            if k not in orientations or taken.get(k, 0) >= per_orientation or \
                    sc < cfg.rival_orientation_pre_fraction * best_pre:
                continue
            if all(_distinct(candidates[i][2], candidates[j][2], cfg, voxel) for j in keep):
                keep.append(i)
                taken[k] = taken.get(k, 0) + 1

    # the best distinct candidate of the winner's own orientation (its turn end for end about the
    # up axis): the max_refined slots can all go to the other orientations' turned poses, which
    # pre-score as well at the loose threshold (held-out campaign 2468/910, a horizontal prismatic
    # stack: its own turn, the truth, pre-scored fourth, 0.919 against 0.923, was never refined,
    # and the module was placed 180 degrees off with 24 points ok)
    keep_rivals({k_top}, 1)
    # and the best candidate of every other resting orientation that pre-scores close to the best
    # (upside down, end for end): without it a wrong orientation could win with no rival from
    # another one scored at all, so neither symmetry check ran (a held-out campaign placed a
    # module upside down so, margin 0.15)
    # (two distinct ones each: turned over about either horizontal axis, only one has the right yaw)
    keep_rivals({c[1] for c in candidates} - {k_top}, 2)

    def refined(k: int, T: np.ndarray) -> tuple[float, np.ndarray, float]:
        """``(fitness, pose, rmse)`` of the pose ``T`` of orientation ``k`` after ICP."""
        sub = _to_o3d(f_ref.points[vis_f[k]], f_ref.normals[vis_f[k]])
        Tr = _refine(sub, dst_pcd, T, cfg, voxel) if tres.valid else T
        fit, rmse = _score(tree, f_ref.points[vis_f[k]], Tr, thr)
        return fit, Tr, rmse

    scored = []
    for i in keep:
        name, k, T = candidates[i]
        fit, Tr, rmse = refined(k, T)
        scored.append((fit, -i, name, k, Tr, rmse))
    scored.sort(key=lambda x: (x[0], x[1]), reverse=True)
    # the best pose turned over end for end, about either of the module's horizontal axes, is
    # always a rival: the opposite resting orientation with the yaw that pose implies (held-out
    # campaign 3131/196, a stack on a pallet: kept upside down, 255 mm off, by a margin of 0.157
    # over rivals that were all turned about the vertical as well, so the right pose never met it)
    if cfg.flip_check and tres.valid:
        _, _, name0, k0, T0, _ = scored[0]
        for n, (fn, j, T) in enumerate(turned_over(k0, T0)):
            if all(_distinct(T, c[4], cfg, voxel) for c in scored):
                fit_o, Tr, rmse_o = refined(j, T)
                name = f"p{j}:{name0.split(':', 1)[1]}+over_{fn}"
                scored.append((fit_o, -(len(candidates) + n), name, j, Tr, rmse_o))
        scored.sort(key=lambda x: (x[0], x[1]), reverse=True)
    log.debug("coarse: refined %s", [(c[2], round(c[0], 3)) for c in scored])
    # The best fit wins; its margin is ``1 - rival / fit`` against the best distinct rival (as
    # tuned on Table 2: a flip about the up axis moves terminals and busbars by a module's width,
    # which the fitness sees). Across resting orientations (upside down, end for end) the
    # fitness can be fooled (identical end plates, telling features of a few mm), so a rival
    # there must also lose the full-resolution check on the points where the two poses differ:
    # if it does not, the pose is ambiguous (margin 0); if it does, the smaller margin counts.
    fit, _, chosen, k_best, T_best, rmse = scored[0]
    rivals: list = []  # distinct from the chosen pose and from each other (ICP may join two)
    for c in scored[1:]:
        if all(_distinct(T, c[4], cfg, voxel) for T in [T_best] + [r[4] for r in rivals]):
            rivals.append(c)
    rival = max((c[0] for c in rivals), default=float("nan"))
    margins = [0.0 if fit <= 0 else max(0.0, 1.0 - c[0] / fit) for c in rivals]
    bound = cfg.noise_bound_factor * voxel
    axis_ref = unit(np.asarray(reference.stack_axis, float)) if is_model and reference.stack_axis is not None \
        else None
    if axis_ref is not None:
        s_mid = src_all @ axis_ref - 0.5 * sum(reference.stack_span)  # each feature's distance from the middle

    def consistent(T: np.ndarray, name: str) -> int:
        """Correspondences that support the pose ``T`` of candidate ``name``: those within the noise
        bound under it, or, for a TEASER++ pose itself (no flip, no turn), that run's inliers where
        they are more (a grown stack's end features lie beyond the bound of the refined pose)."""
        r = apply(T, src_all) - dst_all
        if axis_ref is None:
            ok = np.linalg.norm(r, axis=1) <= bound
        else:  # along the stack, a grown stack's features lie farther off the rigid pose the farther out
            a = T[:3, :3] @ axis_ref
            along = r @ a
            across = np.linalg.norm(r - np.outer(along, a), axis=1)
            ok = (across <= bound) & (np.abs(along) <= bound + cfg.inlier_stack_growth * np.abs(s_mid))
        n = int(np.count_nonzero(ok))
        return max(n, len(hyps[name].inliers)) if name in hyps else n

    asym_margin = float("nan")
    if cfg.asymmetry_check and tres.valid and any(c[3] != k_best for c in rivals):
        S = np.asarray(scan.points, float)
        Sn = None if scan.normals is None else np.asarray(scan.normals, float)
        s_tree = kd_tree(S) if scan_tree is None else scan_tree
        R_pts = np.asarray(reference.points, float)
        masks = [np.asarray(m, bool) for _, m in placements]
        sub = max(1, len(R_pts) // 60000)
        ref_trees = ReferenceTrees.of(R_pts[::sub])  # the same points for every pair: built once
        asym_margin = 1.0
        for i, other in enumerate(rivals):
            if other[3] == k_best:
                continue
            sa, sb, _ = asymmetry_scores(R_pts[::sub], masks[k_best][::sub], masks[other[3]][::sub],
                                         np.linalg.inv(T_best) @ other[4], partial(apply, T_best),
                                         partial(apply, other[4]), S, Sn, s_tree, cfg, ref_trees=ref_trees)
            log.info("coarse: %s (%.3f) vs %s (%.3f) where they differ", chosen, sa, other[2], sb)
            d = max(0.0, sa - sb) if np.isfinite(sa) and np.isfinite(sb) else 0.0
            if d < cfg.deformed_min_margin:  # inconclusive rigidly: ambiguous unless the deformed check decides
                d = 0.0
            margins[i] = min(margins[i], d)
            asym_margin = min(asym_margin, d)
    margin = float(min(margins, default=1.0))
    order = np.argsort(margins, kind="stable")
    rival_list = tuple(Rival(rivals[i][4], int(rivals[i][3]), rivals[i][2], float(margins[i]),
                             consistent(rivals[i][4], rivals[i][2])) for i in order)
    if chosen != "p0:teaser":
        log.info("coarse: candidate %s fits best (%.3f)", chosen, fit)
    t4 = time.perf_counter()
    timings = {"features": t1 - t0, "matching": t2 - t1, "teaser": t3 - t2, "refine": t4 - t3,
               "total": t4 - t0}
    n_c = len(corr)
    hres = hyps.get(chosen.split("+")[0], tres)
    up_ref = T_best[:3, :3].T @ up_cam if up_cam is not None else ups[k_best]
    n_in = consistent(T_best, chosen)
    return CoarseResult(T_best, bool(tres.valid), n_c, n_in, n_in / n_c if n_c else 0.0, hres.max_clique_size,
                        hres.certificate, fit, rmse, margin, rival, chosen, hres, int(k_best),
                        unit(up_ref), tuple(float(v) for v in pre_by_k), asym_margin,
                        rival_list, timings)
