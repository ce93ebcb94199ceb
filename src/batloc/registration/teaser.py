"""TEASER++: certifiable robust registration of 3D correspondences (Yang, Shi & Carlone, T-RO 2020).

Given putative correspondences ``dst_i ~ s R src_i + t`` (most of them possibly wrong) and a
bound ``noise_bound`` on the inliers' error, :func:`teaser_register` runs the decoupled
TEASER++ pipeline:

1. translation- and rotation-invariant measurements (TIMs) of correspondence pairs;
2. scale: known (1, the default) or estimated by adaptive voting over the scale TIMs;
3. pairwise-consistency graph and its maximum clique (exact branch and bound, or the k-core
   pruned greedy heuristic), with a time bound;
4. rotation by GNC-TLS over the clique's TIMs;
5. translation by component-wise adaptive voting;
6. optionally, the optimality certificate of the rotation (Douglas-Rachford splitting on
   the dual of the TLS rotation problem's SDP relaxation), see :mod:`._certify`.

Unlike the upstream C++ library (commit f91cfdb), every setting of :class:`TeaserConfig` is
honoured and echoed back in :attr:`TeaserResult.config`, nothing is kept between calls (no
solver object to reuse), and clique ids are the correspondences' own 0-based indices.
"""
from __future__ import annotations

import functools
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..errors import InputError
from ..transforms import rotation_between
from ._certify import Certificate, certify_rotation
from ._gnc import clique_rotation, gnc_tls_rotation
from ._maxclique import max_clique
from ._tims import all_finite, consistency_graph, graph_from_pairs, pair_scales
from ._voting import adaptive_voting, clique_translation

log = logging.getLogger(__name__)

__all__ = ["RotationPrior", "TeaserConfig", "TeaserResult", "Certificate", "teaser_register", "warm_up"]


class RotationPrior(BaseModel):
    """Prior on the rotation: ``R @ axis_src`` lies within ``max_angle_deg`` of ``axis_dst``.

    Used for an upright object on a turntable: ``axis_src`` is the model's up axis and
    ``axis_dst`` the table's up axis seen in the destination frame; the search is then
    yaw about ``axis_dst`` plus a tilt of at most ``max_angle_deg``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    axis_src: tuple[float, float, float] = Field((0.0, 0.0, 1.0), description="the model's up axis, source "
                                                 "frame (unit vector; normalised on input)")
    axis_dst: tuple[float, float, float] = Field((0.0, 0.0, 1.0), description="the table's up axis seen in the "
                                                 "destination frame (unit vector; normalised on input)")
    max_angle_deg: float = Field(5.0, ge=0.0, le=180.0, description="largest angle between R @ axis_src and "
                                 "axis_dst (degrees)")

    @field_validator("axis_src", "axis_dst")
    @classmethod
    def _unit(cls, v):
        n = float(np.linalg.norm(v))
        if not np.isfinite(n) or n < 1e-9:
            raise ValueError("axis must be a non-zero finite 3-vector")
        return tuple(float(x) / n for x in v)


class TeaserConfig(BaseModel):
    """Settings of :func:`teaser_register` (defaults are those of the paper / TEASER++).

    Each field's meaning and unit is its ``Field(description=...)``; lengths are in the data's
    units (mm for batloc clouds).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    noise_bound: float = Field(1.0, gt=0.0, description="bound on an inlier correspondence's error "
                               "|dst - (s R src + t)| (data units: mm for batloc clouds)")
    cbar2: float = Field(1.0, gt=0.0, description="TLS truncation (squared, in units of the noise bound)")
    estimate_scaling: bool = Field(False, description="False: known scale 1; True: estimate the scale by "
                                   "adaptive voting over all pairs")
    clique: Literal["exact", "heuristic"] = Field(
        "exact", description="maximum clique solver: exact branch and bound, or the k-core pruned greedy heuristic")
    clique_time_limit_s: float = Field(10.0, gt=0.0, description="wall-clock bound on the clique search (s); "
                                       "the best clique so far is used past it")
    clique_max_steps: int | None = Field(None, ge=1, description="bound on the exact clique search's branch steps "
                                         "(count; None: none): the best clique so far is used past it. Unlike the "
                                         "wall clock it gives the same clique whatever the machine's load")
    rotation_tim_graph: Literal["chain", "complete"] = Field(
        "chain", description="TIMs of the clique given to the rotation solver: a ring through the clique "
        "(K TIMs, upstream's default) or every pair (K(K-1)/2)")
    rotation_gnc_factor: float = Field(1.4, gt=1.0, description="GNC-TLS: factor the surrogate's mu grows by "
                                       "per iteration (ratio)")
    rotation_max_iterations: int = Field(100, ge=1, description="GNC-TLS iterations at most (count)")
    rotation_cost_threshold: float = Field(1e-6, ge=0.0, description="GNC-TLS stops when the cost changes by "
                                           "less than this (squared data units)")
    certify: bool = Field(False, description="run the optimality certifier on the rotation (adds one 4(K+1) "
                          "eigenproblem per iteration, K = rotation TIMs: keep it for cliques up to a few hundred)")
    certify_max_iterations: int = Field(200, ge=1, description="Douglas-Rachford iterations of the certifier "
                                        "(count)")
    certify_tolerance: float = Field(1e-3, ge=0.0, description="relative suboptimality at or below which the "
                                     "rotation counts as certified (fraction)")
    certify_max_tims: int = Field(300, ge=1, description="above this many rotation TIMs (count) the certifier "
                                  "is not run (its matrices are 4(K+1) square): certified=False, suboptimality=inf")
    rotation_prior: RotationPrior | None = Field(None, description="restrict the rotation (upright search); "
                                                 "None: all of SO(3)")


_EMPTY = np.zeros(0, dtype=np.int64)
_EYE4 = np.eye(4)


@dataclass(frozen=True)
class TeaserResult:
    """Result of :func:`teaser_register` (same fields whatever the settings).

    Attributes
    ----------
    transform : ndarray, shape (4, 4)
        ``src -> dst``: rotation ``R`` in ``[:3, :3]``, translation ``t`` in ``[:3, 3]``; a
        point maps as ``scale * R @ p + t`` (with the known scale 1: an ordinary rigid
        transform).
    scale : float
    valid : bool
        False when too few consistent correspondences were found (clique < 3, or < 2 with a
        rotation prior); ``transform`` is then the identity.
    rotation_inliers : ndarray of int64
        Input indices of clique members that belong to at least one inlier TIM of GNC-TLS.
    translation_inliers : ndarray of int64
        Input indices of clique members within ``noise_bound`` of the voted translation in
        every component.
    inliers : ndarray of int64
        Final inliers (input order, ascending) = translation inliers.
    max_clique : ndarray of int64
        Input indices of the maximum clique, ascending.
    max_clique_size : int
    clique_optimal : bool
        The clique is proven maximum.
    clique_timed_out : bool
    n_rotation_tims : int
        TIMs given to GNC-TLS (``rotation_tim_graph``: K for "chain", K(K-1)/2 for "complete").
    certificate : Certificate or None
        None unless ``config.certify``.
    n_correspondences : int
    config : TeaserConfig
        The settings actually used.
    timings : dict of str to float
        Seconds: ``graph``, ``max_clique``, ``rotation``, ``translation``, ``certification``,
        ``total``.
    """

    transform: np.ndarray
    scale: float
    valid: bool
    rotation_inliers: np.ndarray
    translation_inliers: np.ndarray
    inliers: np.ndarray
    max_clique: np.ndarray
    max_clique_size: int
    clique_optimal: bool
    clique_timed_out: bool
    n_rotation_tims: int
    certificate: Certificate | None
    n_correspondences: int
    config: TeaserConfig
    timings: dict = field(default_factory=dict)

    @property
    def rotation(self) -> np.ndarray:
        """Rotation part R (3, 3)."""
        return self.transform[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        """Translation t (3,)."""
        return self.transform[:3, 3]


def _check_inputs(src, dst) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(src, dtype=np.float64)
    b = np.asarray(dst, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or b.shape != a.shape:
        raise InputError(None, f"correspondences must be two (N, 3) arrays of the same shape, got "
                               f"{a.shape} and {b.shape}")
    a = np.ascontiguousarray(a)
    b = np.ascontiguousarray(b)
    if not all_finite(a, b):
        raise InputError(None, "correspondences contain NaN or inf; drop those rows first")
    return a, b


@functools.lru_cache(maxsize=64)
def _pairs(k: int) -> tuple[np.ndarray, np.ndarray]:
    """``np.triu_indices(k, 1)``, kept (read-only): it costs ~12 us per call, as much as the
    whole rotation step of a small clique."""
    i, j = np.triu_indices(k, 1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


def _rotation_tims(clique: np.ndarray, graph: str) -> tuple[np.ndarray, np.ndarray]:
    k = len(clique)
    if graph == "complete" or k <= 3:
        i, j = _pairs(k) if k <= 256 else np.triu_indices(k, 1)
    else:
        i = np.arange(k)
        j = (i + 1) % k
    return clique[i], clique[j]


def teaser_register(src: np.ndarray, dst: np.ndarray, config: TeaserConfig | None = None
                    ) -> TeaserResult:
    """Robust registration of putative correspondences by TEASER++.

    Parameters
    ----------
    src, dst : ndarray, shape (N, 3)
        Row i of ``src`` is believed to match row i of ``dst`` (mm in batloc).
    config : TeaserConfig, optional
        Settings; ``TeaserConfig()`` when omitted.

    Returns
    -------
    TeaserResult
        ``transform`` maps ``src`` to ``dst``.

    Raises
    ------
    InputError
        When the arrays are not matching (N, 3) arrays of finite numbers.
    """
    cfg = config if config is not None else _default_config()
    t0 = time.perf_counter()
    a, b = _check_inputs(src, dst)
    n = len(a)
    timings = {"graph": 0.0, "max_clique": 0.0, "rotation": 0.0, "translation": 0.0,
               "certification": 0.0, "total": 0.0}
    nb = cfg.noise_bound
    cbar2 = cfg.cbar2
    thr = 2.0 * nb * math.sqrt(cbar2)
    prior = cfg.rotation_prior
    axis = None
    if prior is not None:
        axis = (np.array(prior.axis_src), np.array(prior.axis_dst),
                2.0 * np.sin(np.deg2rad(prior.max_angle_deg) / 2.0))

    # -- scale and the consistency graph
    scale = 1.0
    if cfg.estimate_scaling and n >= 2:
        vals, bnds, ii, jj = pair_scales(a, b, 2.0 * nb)
        scale, keep = adaptive_voting(vals, bnds, cbar2)
        if not np.isfinite(scale) or scale <= 0:
            scale = 1.0
        if axis is not None:
            # the prior's axis test as well, on the kept pairs
            da = a[jj] - a[ii]
            db = b[jj] - b[ii]
            la = np.linalg.norm(da, axis=1)
            keep &= np.abs(db @ axis[1] - scale * (da @ axis[0])) <= thr + scale * la * axis[2]
        adj = graph_from_pairs(n, ii, jj, keep)
    else:
        adj = consistency_graph(a, b, thr, 1.0, axis)
    t1 = time.perf_counter()
    timings["graph"] = t1 - t0

    # -- maximum clique
    cl = max_clique(adj, exact=cfg.clique == "exact", time_limit_s=cfg.clique_time_limit_s,
                    max_steps=cfg.clique_max_steps)
    clique = cl.vertices
    t2 = time.perf_counter()
    timings["max_clique"] = t2 - t1
    if cl.timed_out:
        log.info("max clique search stopped after %d steps, %.3g s (limits %s steps, %.3g s; clique of %d, "
                 "max core %d)", cl.steps, timings["max_clique"], cfg.clique_max_steps, cfg.clique_time_limit_s,
                 len(clique), cl.max_core)

    k = len(clique)
    min_size = 2 if prior is not None else 3
    if k < min_size:
        timings["total"] = time.perf_counter() - t0
        return TeaserResult(np.eye(4), float(scale), False, _EMPTY, _EMPTY, _EMPTY, clique,
                            k, cl.optimal, cl.timed_out, 0, None, n, cfg, timings)

    # -- rotation by GNC-TLS over the clique's TIMs
    complete = cfg.rotation_tim_graph == "complete" or k <= 3
    n_tims = k * (k - 1) // 2 if complete else k
    beta = thr / math.sqrt(cbar2)  # the TIMs' noise bound, 2 noise_bound
    nb2 = max(beta ** 2 * cbar2, 1e-16)  # as gnc_tls_rotation
    T = _EYE4.copy()
    R = T[:3, :3]
    rot_in = clique_rotation(a, b, clique, float(scale), complete, nb2, float(cfg.rotation_gnc_factor),
                             int(cfg.rotation_max_iterations), float(cfg.rotation_cost_threshold), R)
    A = B = None
    if prior is not None or cfg.certify:
        ti, tj = _rotation_tims(clique, cfg.rotation_tim_graph)
        A = scale * (a[tj] - a[ti])
        B = b[tj] - b[ti]
    if prior is not None:
        tilt = np.degrees(np.arccos(np.clip(R @ axis[0] @ axis[1], -1.0, 1.0)))
        if tilt > prior.max_angle_deg:
            gnc = dict(noise_bound=beta, cbar2=cbar2, gnc_factor=cfg.rotation_gnc_factor,
                       max_iterations=cfg.rotation_max_iterations, cost_threshold=cfg.rotation_cost_threshold)
            R0 = rotation_between(axis[0], axis[1])
            Ry, tim_in, _ = gnc_tls_rotation(A @ R0.T, B, yaw_axis=axis[1], **gnc)
            R[:] = Ry @ R0
            used = np.zeros(n, bool)  # the clique's points in an inlier TIM, sorted (np.unique, faster)
            used[ti[tim_in]] = True
            used[tj[tim_in]] = True
            rot_in = np.flatnonzero(used)
    t3 = time.perf_counter()
    timings["rotation"] = t3 - t2

    # -- translation by component-wise adaptive voting over the clique
    trans_in = clique_translation(a, b, clique, R, float(scale), max(float(nb), 1e-15), float(cbar2), T[:3, 3])
    t4 = time.perf_counter()
    timings["translation"] = t4 - t3

    cert = None
    if cfg.certify and n_tims > cfg.certify_max_tims:
        log.warning("certification skipped: %d rotation TIMs > certify_max_tims=%d",
                    n_tims, cfg.certify_max_tims)
        cert = Certificate(False, float("inf"), 0)
    elif cfg.certify:
        cert = certify_rotation(A, B, R.copy(), beta, cbar2, max_iterations=cfg.certify_max_iterations,
                                tolerance=cfg.certify_tolerance)
        timings["certification"] = time.perf_counter() - t4

    timings["total"] = time.perf_counter() - t0
    return TeaserResult(T, float(scale), True, rot_in, trans_in, trans_in, clique, k,
                        cl.optimal, cl.timed_out, n_tims, cert, n, cfg, timings)


@functools.lru_cache(maxsize=1)
def _default_config() -> TeaserConfig:
    """``TeaserConfig()``, built once (it is frozen; validating it costs a few microseconds)."""
    return TeaserConfig()


def warm_up() -> float:
    """Load the compiled kernels (numba, cached on disk after the first compilation) by solving
    a tiny problem with every code path (exact and heuristic clique, prior, scale); call it once
    at start-up so the first real registration is not slowed by it. Returns the seconds spent."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    a = rng.normal(size=(12, 3))
    b = a + 0.001 * rng.normal(size=(12, 3))
    teaser_register(a, b, TeaserConfig(noise_bound=0.01))
    teaser_register(a, b, TeaserConfig(noise_bound=0.01, clique="heuristic", estimate_scaling=True,
                                       rotation_prior=RotationPrior(max_angle_deg=10.0)))
    return time.perf_counter() - t0
