"""BCPD++ of the posed reference onto the scan: the first part of the deform stage
(:mod:`batloc.registration.deform`); public through :mod:`batloc.registration.fine`.

``bcpd_plus`` downsamples the reference (already moved into the camera frame by the
coarse rigid pose) and the scan to about ``n_points`` each, registers them with BCPD, and
carries the support points along with the deformation by BCPD++'s Gaussian-process
interpolation, each with a posterior standard deviation in mm. The registration never runs
at full density.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from .._threads import kd_query, kd_tree
from ..errors import InputError
from ..transforms import pca_normals
from ._downsample import downsample_indices
from ._gp import DisplacementField
from .bcpd import BCPDConfig, BCPDInit, bcpd

log = logging.getLogger(__name__)

__all__ = ["FineConfig", "FineResult", "bcpd_plus", "DEFAULT_FINE_BCPD"]

#: BCPD settings of the fine stage (mm data; lengths in the config are normalised units).
#: Tuned on the digital twin (bench/bench_fine.py): joint normalisation by the scan's spread,
#: rigid global part (s = 1: the coarse stage fixed the scale), a stiff smooth prior
#: (beta = 8 normalised units; 16 was tuned on pouch modules, 8 is as good there and better on
#: prismatic ones: P95 1.77 -> 1.60 mm, worst point 2.63 -> 2.17 mm on twin seeds 600-602,
#: while 4 or 32 are worse), Nystrom for G and for P while
#: sigma is large, then the KD-tree; normal agreement in the matching.
DEFAULT_FINE_BCPD = BCPDConfig(
    omega=0.05, lmbd=20.0, beta=8.0, gamma=10.0, tol=1e-5, max_iter=300, min_iter=30,
    normalize="x", transform="rigid", nystrom_g=150, nystrom_p=100, kdtree=True,
    kdtree_sigma=0.3, kdtree_k=24, normal_tau=0.1, kdtree_reuse=16,
)


class FineConfig(BaseModel):
    """Fine-stage settings (BCPD++ of the reference onto the scan).

    Each field's meaning and unit is its ``Field(description=...)``; lengths are in mm.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_points: int = Field(6500, ge=10, description="reference points kept for the registration, and scan points "
                          "unless n_scan_points is given (count)")
    n_scan_points: int | None = Field(None, ge=10, description="scan points kept (count; None: n_points)")
    voxel_mm: float = Field(4.0, ge=0.0, description="voxel size of the density-equalising downsampling (mm; "
                            "0: plain random)")
    coverage_radius_mm: float = Field(2.0, gt=0.0, description="a deformed reference point counts as covered "
                                      "when a scan point lies this close (mm)")
    use_normals: bool = Field(True, description="weigh normal agreement in the matching")
    normal_k: int = Field(16, ge=3, description="neighbours for normals estimated by PCA (count)")
    seed: int = Field(0, description="seed of the random subsampling")
    bcpd: BCPDConfig = Field(DEFAULT_FINE_BCPD, description="the registration's own parameters (lengths in "
                             "normalised units)")


@dataclass(frozen=True)
class FineResult:
    """Result of :func:`bcpd_plus` (camera frame, mm).

    Attributes
    ----------
    query_deformed : ndarray (K, 3)  support points after the deformation
    query_sigma_mm : ndarray (K,)    their posterior std per coordinate, mm
    source_deformed : ndarray (M', 3) the downsampled reference, deformed
    source_index : ndarray (M',)      its rows in the input reference
    residual_mm : float               median distance of deformed source points to the scan
    coverage : float                  fraction of deformed source points within
                                      ``coverage_radius_mm`` of the scan
    n_iter : int                      BCPD loops
    s, R, t : the similarity part found by BCPD (s = 1 under ``transform="rigid"``)
    deformation : DisplacementField   the deformation of any camera-frame point of the posed
                                      reference: ``deformation.transform(P)`` (K, 3), e.g. the
                                      full-density reference for display (~0.1 s per 100k points)
    timings : dict                    seconds: downsample, bcpd, quality, total (+ BCPD's own)
    sigma2_mm2 : float                BCPD's final noise variance, mm^2 (a warm start's sigma^2)
    """

    query_deformed: np.ndarray
    query_sigma_mm: np.ndarray
    source_deformed: np.ndarray
    source_index: np.ndarray
    residual_mm: float
    coverage: float
    n_iter: int
    s: float
    R: np.ndarray
    t: np.ndarray
    deformation: DisplacementField
    timings: dict = field(default_factory=dict)
    sigma2_mm2: float = float("nan")


def _normals_for(idx: np.ndarray, pts: np.ndarray, normals, k: int, tree: cKDTree | None = None
                 ) -> np.ndarray:
    if normals is not None:
        n = np.asarray(normals, dtype=float)
        if n.shape == pts.shape and np.all(np.isfinite(n[idx])):
            return n[idx]
        log.warning("fine: normals of shape %s do not fit the points %s; estimating them", n.shape, pts.shape)
    return pca_normals(pts[idx], pts, tree, k)


def _points(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
        raise InputError(None, f"{name} must have shape (n, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(None, f"{name} contains NaN or inf; drop those rows first")
    return a


def bcpd_plus(reference, scan, query, config: FineConfig | None = None, *,
              reference_normals=None, scan_normals=None, init: FineResult | None = None,
              init_sigma_factor: float = 1.0, scan_tree: cKDTree | None = None) -> FineResult:
    """Deform the posed reference onto the scan and carry the support points along (BCPD++ alone:
    :func:`batloc.registration.fine.fine_register` adds the corrections).

    The arguments are :func:`~batloc.registration.fine.fine_register`'s first six: reference
    (M, 3), scan (N, 3) and query (K, 3) in the camera frame after the coarse pose (mm), the
    :class:`FineConfig`, and the reference's and the scan's normals (sign free; the missing ones
    estimated by PCA over ``normal_k`` neighbours, at the downsampled points only, when
    ``config.use_normals``). ``scan_tree``: a ``cKDTree`` over ``scan`` already built (the
    pipeline's), else one is built. Returns a :class:`FineResult`.

    ``init``, an earlier result on the same posed reference (e.g. from fewer views), warm-starts
    BCPD: the downsampled reference starts where ``init``'s field carries it, with its
    similarity part and ``init_sigma_factor`` times its final sigma^2.
    """
    cfg = config or FineConfig()
    t0 = time.perf_counter()
    ref = _points(reference, "reference")
    scn = _points(scan, "scan")
    qry = _points(query, "query") if len(np.asarray(query)) else np.zeros((0, 3))
    rng = np.random.default_rng(cfg.seed)
    iy = downsample_indices(ref, cfg.n_points, cfg.voxel_mm, rng)
    ix = downsample_indices(scn, cfg.n_scan_points or cfg.n_points, cfg.voxel_mm, rng)
    t1 = time.perf_counter()
    nx = ny = None
    if scan_tree is None or scan_tree.n != len(scn):
        scan_tree = kd_tree(scn)
    if cfg.use_normals:
        ny = _normals_for(iy, ref, reference_normals, cfg.normal_k)
        nx = _normals_for(ix, scn, scan_normals, cfg.normal_k, scan_tree)
    t1b = time.perf_counter()
    warm = None
    if init is not None:
        warm = BCPDInit(np.asarray(init.deformation.transform(ref[iy])), init.s, init.R, init.t,
                        init_sigma_factor * init.sigma2_mm2)
    res = bcpd(scn[ix], ref[iy], cfg.bcpd, query=qry, normals_x=nx, normals_y=ny, init=warm)
    t2 = time.perf_counter()
    dist, _ = kd_query(scan_tree, res.y)
    residual = float(np.median(dist))
    coverage = float(np.mean(dist <= cfg.coverage_radius_mm))
    t3 = time.perf_counter()
    tim = {"downsample": t1 - t0, "normals": t1b - t1, "bcpd": t2 - t1b, "quality": t3 - t2, "total": t3 - t0}
    tim.update({f"bcpd_{k}": v for k, v in res.timings.items()})
    log.info("fine: %d loops, residual %.3f mm, coverage %.3f, %.2f s", res.n_iter, residual,
             coverage, tim["total"])
    return FineResult(
        query_deformed=res.query_y, query_sigma_mm=res.query_std, source_deformed=res.y,
        source_index=iy, residual_mm=residual, coverage=coverage, n_iter=res.n_iter,
        s=res.s, R=res.R, t=res.t, deformation=res.deformation, timings=tim, sigma2_mm2=res.sigma2,
    )
