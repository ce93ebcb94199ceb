"""Streaming merge of turntable views into the camera frame at table angle 0."""
from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .._threads import kd_query
from ..errors import InputError
from ..transforms import apply, check_rigid, grid_keys, orient, rot_z
from ..types import Cloud, ViewSet
from ._cluster import module_mask
from ._config import PreprocessConfig
from ._fast import warm_up
from ._preprocess import ViewResult, preprocess_view
from ._voxel import voxel_downsample

log = logging.getLogger(__name__)

__all__ = ["MergeResult", "Merger", "merge_views", "preprocess_scan", "looks_merged", "orient_merged_normals",
           "view_gap"]

_DEFAULT = PreprocessConfig()
_VIEW_COUNTS = ("raw", "cropped", "downsampled", "inliers")


@dataclass(frozen=True)
class MergeResult:
    """The merged, segmented module cloud.

    Attributes
    ----------
    cloud : Cloud
        Points (M, 3) mm in the camera frame at table angle 0; unit normals (M, 3), each toward
        the camera position of the view that saw it (outward).
    n_views : int
    n_points : dict of str to int
        Summed over views: ``raw``, ``cropped``, ``downsampled``, ``inliers``; then ``merged``
        (all views together), ``homogenised`` (after the merge voxel) and ``module`` (kept by
        DBSCAN; the cloud's size).
    timings_s : dict of str to float
        ``preprocessing`` (all views), ``merging`` (transform, homogenise, DBSCAN, the view gap) and the parts:
        ``crop``, ``downsample``, ``outliers_normals``, ``transform``, ``homogenise``, ``dbscan``, ``view_gap``; and
        ``warm_up``, loading the compiled kernels (once per process, when the merger is made,
        before any view: counted in neither preprocessing nor merging).
    time_left_after_last_view_s : float
        Seconds from the arrival of the last view to the finished merge (its preprocessing plus
        the merging): the latency a turntable cell sees when views are processed as they come.
    n_clusters : int
        DBSCAN clusters found in the merged cloud (the module is the largest).
    view_angles_deg : tuple of float
        The table angle of every merged view, in the order they were added; empty for a single
        scan (:func:`preprocess_scan`: which views a merged scan came from is not known).
    view_gap_mm : float
        How far neighbouring views disagree where they see the same surface (:func:`view_gap`);
        NaN with fewer than two views.
    """

    cloud: Cloud
    n_views: int
    n_points: dict
    timings_s: dict
    time_left_after_last_view_s: float
    n_clusters: int
    view_angles_deg: tuple[float, ...] = ()
    view_gap_mm: float = float("nan")


class Merger:
    """Merge views as they arrive (the work overlaps the turntable's motion).

    Parameters
    ----------
    object_to_camera : ndarray, shape (4, 4)
        Turntable calibration (object frame at table angle 0 -> camera), mm.
    config : PreprocessConfig

    Examples
    --------
    >>> m = Merger(T_object_to_camera)
    >>> for angle, cloud in views:
    ...     m.add_view(cloud, angle)
    >>> result = m.finish()
    """

    def __init__(self, object_to_camera: np.ndarray, config: PreprocessConfig = _DEFAULT):
        t0 = time.perf_counter()
        warm_up()  # before the first view arrives (the table is still turning to it)
        self._t_warm = time.perf_counter() - t0
        self._T_oc = check_rigid(object_to_camera, None, "object_to_camera")
        self._T_co = np.linalg.inv(self._T_oc)
        self._cfg = config
        self._pts: list[np.ndarray] = []
        self._nrm: list[np.ndarray] = []
        self._views: list[ViewResult] = []
        self._angles: list[float] = []
        self._t_transform = 0.0
        self._t_last_arrival: float | None = None
        self._finished = False
        self._gap_cache: dict = {}

    @property
    def n_views(self) -> int:
        return len(self._views)

    def add_view(self, cloud: Cloud, angle_deg: float) -> ViewResult:
        """Preprocess one capture now and keep it, rotated into the angle-0 camera frame.

        Parameters
        ----------
        cloud : Cloud
            The capture, points (N, 3) mm in the camera frame at table angle ``angle_deg``.
        angle_deg : float
            Table angle (right-hand about object +z).

        Returns
        -------
        ViewResult
            The view's own result (in its camera frame).
        """
        if self._finished:
            raise RuntimeError("Merger.finish() was already called; start a new Merger")
        self._t_last_arrival = time.perf_counter()
        try:
            v = preprocess_view(cloud, self._T_oc, self._cfg)
        except InputError as e:
            raise InputError(e.path, f"view at table angle {float(angle_deg):g} deg: {e.problem}") from None
        t0 = time.perf_counter()
        # p_cam0 = T_oc @ Rz(-angle) @ T_co @ p_cam
        T = self._T_oc @ rot_z(-float(angle_deg)) @ self._T_co
        self._pts.append(apply(T, v.cloud.points))
        self._nrm.append(apply(T, v.cloud.normals, rotate_only=True))
        self._t_transform += time.perf_counter() - t0
        self._views.append(v)
        self._angles.append(float(angle_deg))
        return v

    def finish(self) -> MergeResult:
        """Homogenise the density, segment the module with DBSCAN and return the result."""
        res = self.so_far()
        self._finished = True
        return res

    def so_far(self) -> MergeResult:
        """The views added so far, merged as :meth:`finish` would, the merger staying open for
        more (the cell service runs the pipeline on them while the table turns to the last view)."""
        if not self._views:
            raise InputError(None, "no views were added: a merge needs at least one capture")
        from concurrent.futures import ThreadPoolExecutor

        def gap_timed():
            t0 = time.perf_counter()
            g = view_gap(self._pts, self._nrm, self._angles, cache=self._gap_cache)
            return g, time.perf_counter() - t0

        # the calibration check beside the merge, on the other core (both mostly outside the GIL)
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="batloc-gap") as ex:
            fut = ex.submit(gap_timed)
            res = _finish(list(self._pts), list(self._nrm), list(self._views), self._cfg, self._t_transform)
            t_merged = time.perf_counter()
            gap, t_gap = fut.result()
        t_end = time.perf_counter()
        t = {**res.timings_s, "warm_up": self._t_warm, "view_gap": t_gap}
        t["merging"] += t_end - t_merged  # a part of the merge (it checks the calibration the merge used)
        return MergeResult(res.cloud, res.n_views, res.n_points, t,
                           float(t_end - self._t_last_arrival), res.n_clusters, tuple(self._angles), gap)


def view_gap(points: list, normals: list, angles_deg: list, *, max_step_deg: float = 60.0,
             radius_mm: float = 6.0, sample: int = 3000, cache: dict | None = None) -> float:
    """How far neighbouring turntable views disagree where they see the same surface (mm).

    Views merged with the right turntable calibration lie on one another to within the
    camera's noise; with a wrong one (a tilted or shifted table axis) each view is off by a
    different rigid motion, so neighbouring views see the same face millimetres apart. For each
    pair of views at most ``max_step_deg`` apart, up to ``sample`` points of the one get the
    point-to-plane distance to their nearest neighbour in the other (within ``radius_mm``, normals
    within 45 degrees: the same face); the pair's median, then the median over pairs.

    Parameters
    ----------
    points, normals : list of ndarray, shape (n_k, 3)
        Each view's points and unit normals, merged frame (mm).
    angles_deg : list of float
        Their table angles.
    cache : dict, optional
        Kept between calls on a growing list of views (a :class:`Merger`'s, called after every
        view): each view's thinned points and tree, each pair's medians, so a new view costs its
        own pairs only.

    Returns
    -------
    float
        The misalignment beyond the noise; NaN with fewer than two views or no pair that overlaps.
    """
    from scipy.spatial import cKDTree

    order = np.argsort(np.mod(angles_deg, 360.0))
    a = np.mod(np.asarray(angles_deg, float), 360.0)[order]
    pairs = []
    for k in range(len(a) if len(a) > 2 else len(a) - 1):  # around the table; two views: one pair
        nxt = (k + 1) % len(a)
        step = np.mod(a[nxt] - a[k], 360.0)
        if 0.0 < step <= max_step_deg or 0.0 < 360.0 - step <= max_step_deg and len(a) == 2:
            pairs.append((order[k], order[nxt]))
    memo = {} if cache is None else cache

    def view(v):
        # at most 8000 points a view: the statistic needs no more, the service's latency less
        if ("view", v) not in memo:
            s = max(1, len(points[v]) // 8000)
            memo["view", v] = (points[v][::s], normals[v][::s], cKDTree(points[v][::s]))
        return memo["view", v]

    def plane_gap(q, nq, v, k_nn):
        """Median point-to-plane distance of ``q`` to their ``k_nn``-th nearest point of view ``v``
        (on the same face), or NaN."""
        P, N, t = view(v)
        d, k = kd_query(t, q, k_nn, radius_mm)
        if k_nn > 1:
            d, k = d[:, -1], k[:, -1]
        ok = np.isfinite(d)
        ok[ok] &= np.einsum("ij,ij->i", nq[ok], N[k[ok]]) > np.cos(np.radians(45.0))
        if ok.sum() < 50:
            return float("nan")
        return float(np.median(np.abs(np.einsum("ij,ij->i", q[ok] - P[k[ok]], N[k[ok]]))))

    def pair(i, j):
        if len(points[i]) < 50 or len(points[j]) < 50:
            return float("nan"), float("nan")
        P, N, _ = view(i)
        step = max(1, len(P) // sample)
        q, nq = P[::step], N[::step]
        g = plane_gap(q, nq, j, 1)
        return g, (plane_gap(q, nq, i, 2) if np.isfinite(g) else float("nan"))  # within the view: its noise

    cross, own = [], []
    for i, j in pairs:
        if ("pair", i, j) not in memo:
            memo["pair", i, j] = pair(i, j)
        g, w = memo["pair", i, j]
        if np.isfinite(g):
            cross.append(g)
            own.append(w)
    if not cross:
        return float("nan")
    c, w = float(np.median(cross)), float(np.nanmedian(own)) if np.isfinite(own).any() else 0.0
    return float(np.sqrt(max(0.0, c * c - w * w)))


def _finish(pts, nrm, views: list[ViewResult], cfg: PreprocessConfig, t_transform: float) -> MergeResult:
    t0 = time.perf_counter()
    P = np.concatenate(pts) if len(pts) > 1 else pts[0]
    N = np.concatenate(nrm) if len(nrm) > 1 else nrm[0]
    n = {k: int(sum(v.n_points[k] for v in views)) for k in _VIEW_COUNTS}
    n["merged"] = int(len(P))
    P, N, _ = voxel_downsample(P, cfg.merge_voxel_mm, N)
    n["homogenised"] = int(len(P))
    t1 = time.perf_counter()
    keep, n_clusters = module_mask(P, cfg.dbscan_voxel_mm, cfg.dbscan_eps_mm, cfg.dbscan_min_points,
                                   cfg.keep_min_fraction)
    P, N = P[keep], N[keep]
    n["module"] = int(len(P))
    t2 = time.perf_counter()
    if n["module"] == 0:
        raise InputError(None, "DBSCAN found no cluster in the merged views: check the crop volume and "
                         "dbscan_eps_mm / dbscan_min_points")
    parts = {k: float(sum(v.timings_s[k] for v in views)) for k in ("crop", "downsample", "outliers_normals")}
    timings = {"preprocessing": float(sum(v.timings_s["total"] for v in views)),
               "merging": float(t_transform + (t2 - t0)),
               **parts, "transform": float(t_transform), "homogenise": float(t1 - t0), "dbscan": float(t2 - t1)}
    return MergeResult(Cloud(P, N), len(views), n, timings, 0.0, n_clusters)


def merge_views(views: ViewSet | Iterable[tuple[float, Cloud]], object_to_camera: np.ndarray,
                config: PreprocessConfig = _DEFAULT) -> MergeResult:
    """Preprocess and merge turntable views (a :class:`~batloc.types.ViewSet` or ``(angle_deg, Cloud)`` pairs).

    Parameters
    ----------
    views : ViewSet or iterable of (float, Cloud)
        Captures in the camera frame with their table angles (deg).
    object_to_camera : ndarray, shape (4, 4)
    config : PreprocessConfig

    Returns
    -------
    MergeResult
    """
    m = Merger(object_to_camera, config)
    for a, c in views:  # a ViewSet iterates as (angle_deg, Cloud), loading one capture at a time
        m.add_view(c, float(a))
    return m.finish()


def looks_merged(points: np.ndarray, *, bin_rad: float = 0.005, depth_gap_mm: float = 10.0,
                 min_fraction: float = 0.25) -> bool:
    """Whether a camera-frame cloud holds several views (surfaces behind surfaces) rather than one capture.

    A single capture has one return per line of sight; a merged scan has the module's front and
    back on the same lines. Lines of sight are binned (``bin_rad`` in the image plane) and the
    cloud counts as merged when more than ``min_fraction`` of the bins holding several points
    span more than ``depth_gap_mm`` in range.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm, camera frame (the camera at the origin, looking along +z)

    Returns
    -------
    bool
    """
    P = np.asarray(points, dtype=np.float64)
    P = P[P[:, 2] > 1e-6]
    if len(P) < 10:
        return False
    rng_ = np.linalg.norm(P, axis=1)
    _, key, _ = grid_keys(np.floor(P[:, :2] / P[:, 2:3] / bin_rad).astype(np.int64))
    order = np.lexsort((rng_, key))
    k, r = key[order], rng_[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    ends = np.r_[starts[1:], len(k)] - 1
    multi = ends > starts
    if not multi.any():
        return False
    span = r[ends[multi]] - r[starts[multi]]
    return bool(np.mean(span > depth_gap_mm) > min_fraction)


def orient_merged_normals(points: np.ndarray, normals: np.ndarray, object_to_camera: np.ndarray | None,
                          config: PreprocessConfig = _DEFAULT) -> np.ndarray:
    """Outward signs for the (sign-free) PCA normals of a scan merged from turntable views.

    A capture's normals face its camera; a merged scan has lost which view saw each point. With
    the turntable calibration: (1) each normal points away from the turntable axis at the
    cloud's median height; (2) where one sign faces a view's camera centre
    (``config.scan_view_angles_deg``) clearly better than the other (best cosine ahead by
    ``config.scan_orient_margin``: surfaces that only cameras above or to one side can see, such
    as faces of terminals and steps that look toward the axis), it takes that sign, since no
    camera sees a surface from behind; (3) ``config.scan_orient_vote_rounds`` rounds of a vote
    among the ``scan_orient_vote_k`` nearest points on the same surface (normals within 37
    degrees, sign ignored) flip the normals their neighbours disagree with. Without the
    calibration: away from the centroid.

    Measured on the twin (seed 0): normals pointing into the module 5.8 % of the points with
    (1) alone, 1.3 % with all three (per-view merging: 0.5 %).

    Parameters
    ----------
    points, normals : ndarray, shape (M, 3)
        Camera frame at table angle 0, mm; unit normals.
    object_to_camera : ndarray, shape (4, 4), or None
    config : PreprocessConfig

    Returns
    -------
    ndarray, shape (M, 3)
        The normals, each flipped or not.
    """
    P = np.asarray(points, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64)
    if object_to_camera is None:
        away = P - P.mean(axis=0)
        return orient(N, away)
    T = np.asarray(object_to_camera, dtype=np.float64)
    T_co = np.linalg.inv(T)
    q = apply(T_co, P)
    away = apply(T, q - [0.0, 0.0, float(np.median(q[:, 2]))], rotate_only=True)
    N = orient(N, away)
    best_plus = np.full(len(P), -np.inf)
    best_minus = np.full(len(P), -np.inf)
    for a in config.scan_view_angles_deg:  # camera centre of the view at table angle a, angle-0 frame
        c = (T @ rot_z(-float(a)) @ T_co)[:3, 3]
        u = c - P
        cos = np.einsum("ij,ij->i", N, u) / np.linalg.norm(u, axis=1)
        best_plus, best_minus = np.maximum(best_plus, cos), np.maximum(best_minus, -cos)
    N = np.where((best_minus > best_plus + config.scan_orient_margin)[:, None], -N, N)
    if config.scan_orient_vote_rounds and len(P) > config.scan_orient_vote_k:
        from scipy.spatial import cKDTree

        _, idx = cKDTree(P).query(P, k=config.scan_orient_vote_k)
        for _ in range(config.scan_orient_vote_rounds):
            dots = np.einsum("ij,ikj->ik", N, N[idx])
            vote = np.sum(np.sign(dots) * (np.abs(dots) > 0.8), axis=1)
            N = np.where((vote < 0)[:, None], -N, N)
    return N


def preprocess_scan(cloud: Cloud, object_to_camera: np.ndarray | None = None,
                    config: PreprocessConfig = _DEFAULT, *, merged: bool | None = None) -> MergeResult:
    """The same filters for one scan (a single capture, or views merged elsewhere), without the
    per-angle rotation.

    Parameters
    ----------
    cloud : Cloud
        Points (N, 3) mm in the camera frame at table angle 0.
    object_to_camera : ndarray, shape (4, 4), or None
        With it: crop volume and table removal; without: the scan must already be segmented
        (outlier removal, voxel, normals and DBSCAN still run).
    config : PreprocessConfig
    merged : bool or None
        True for an already merged scan: normals are then oriented outward by
        :func:`orient_merged_normals` instead of toward the camera. ``None`` (default) decides
        with :func:`looks_merged`.

    Returns
    -------
    MergeResult
        ``n_views`` is 1.
    """
    t_warm = time.perf_counter()
    warm_up()
    t_arrival = time.perf_counter()
    T = None if object_to_camera is None else check_rigid(object_to_camera, None, "object_to_camera")
    v = preprocess_view(cloud, T, config)
    t0 = time.perf_counter()
    P, N = v.cloud.points, v.cloud.normals
    if merged is None:
        merged = looks_merged(P)
        log.info("scan looks like %s", "several merged views" if merged else "one capture")
    if merged:
        N = orient_merged_normals(P, N, T, config)
    res = _finish([P], [N], [v], config, time.perf_counter() - t0)
    return MergeResult(res.cloud, 1, res.n_points, {**res.timings_s, "warm_up": t_arrival - t_warm},
                       float(time.perf_counter() - t_arrival), res.n_clusters)
