"""Per-view preprocessing: crop volume and table plane (object frame), voxel downsampling,
statistical outlier removal and normals oriented toward the camera."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..transforms import check_rigid, unit
from ..types import Cloud
from ._config import PreprocessConfig
from ._fast import cylinder_coords
from ._neighbours import estimate_spacing, knn_stats
from ._voxel import voxel_downsample

log = logging.getLogger(__name__)

__all__ = ["ViewResult", "preprocess_view", "crop_mask"]

_DEFAULT = PreprocessConfig()


@dataclass(frozen=True)
class ViewResult:
    """One preprocessed view.

    Attributes
    ----------
    cloud : Cloud
        Points (M, 3) mm in the view's own camera frame, unit normals (M, 3) toward the camera.
    n_points : dict of str to int
        ``raw`` (input points), ``cropped`` (inside the crop volume, off the table),
        ``downsampled`` and ``inliers`` (after outlier removal; the cloud's size).
    timings_s : dict of str to float
        ``crop``, ``downsample``, ``outliers_normals`` and ``total`` seconds.
    table_offset_mm : float
        Height of the fitted table plane at the axis above the calibrated z = 0 (0 when not fitted).
    table_tilt_deg : float
        Tilt of the fitted table plane against the calibrated one.
    spacing_mm : float
        Median nearest-neighbour distance of the points the outlier filter saw.
    """

    cloud: Cloud
    n_points: dict
    timings_s: dict
    table_offset_mm: float
    table_tilt_deg: float
    spacing_mm: float


def _fit_table(Q: np.ndarray, cfg: PreprocessConfig) -> tuple[np.ndarray, float, float]:
    """Robust plane ``z = a x + b y + c`` through the points (object frame) near z = 0.

    Returns (a, b, c), the offset c (mm) and the tilt (deg); (0, 0, 0) when too few points, an
    implausible fit, or no thin layer (robust spread over ``table_max_spread_mm``: the band then
    holds only the module's lower walls, as in a scan segmented before it came here).
    """
    band = Q[np.abs(Q[:, 2]) < cfg.table_band_mm]
    if len(band) < 50:
        return np.zeros(3), 0.0, 0.0
    if len(band) > 4000:
        band = band[:: len(band) // 4000 + 1]
    A = np.column_stack([band[:, 0], band[:, 1], np.ones(len(band))])
    z = band[:, 2]
    keep = np.ones(len(band), bool)
    coef = np.zeros(3)
    for _ in range(4):
        if keep.sum() < 20:
            return np.zeros(3), 0.0, 0.0
        coef = np.linalg.lstsq(A[keep], z[keep], rcond=None)[0]
        r = z - A @ coef
        mad = 1.4826 * np.median(np.abs(r[keep] - np.median(r[keep])))
        keep = np.abs(r) < max(3.0 * mad, 0.3)
    tilt = float(np.degrees(np.arctan(np.hypot(coef[0], coef[1]))))
    if mad > cfg.table_max_spread_mm:
        # no thin layer: the band holds the module's lower walls, not a table (a scan segmented
        # before it came here); a plane through them would cut the module's bottom off
        log.info("no table in the band about z = 0 (spread %.2f mm); using the calibrated plane z = 0", mad)
        return np.zeros(3), 0.0, 0.0
    if tilt > 2.0 or abs(coef[2]) > cfg.table_band_mm:
        log.warning("table plane fit implausible (tilt %.2f deg, offset %.2f mm); using the calibrated "
                    "plane z = 0", tilt, coef[2])
        return np.zeros(3), 0.0, 0.0
    return coef, float(coef[2]), tilt


def crop_mask(points_camera: np.ndarray, object_to_camera: np.ndarray, config: PreprocessConfig = _DEFAULT
              ) -> tuple[np.ndarray, float, float]:
    """Coarse segmentation: inside the crop cylinder and above the table plane.

    Parameters
    ----------
    points_camera : ndarray, shape (N, 3), mm, camera frame (any table angle: the cylinder and
        the table are symmetric about the axis)
    object_to_camera : ndarray, shape (4, 4)
    config : PreprocessConfig

    Returns
    -------
    mask : ndarray of bool, shape (N,)
    table_offset_mm, table_tilt_deg : float
        The refitted table plane (0, 0 when not refitted).
    """
    Q, inside = cylinder_coords(np.linalg.inv(object_to_camera), points_camera, config.crop_radius_mm,
                                -config.table_band_mm, config.crop_z_max_mm)
    offset = tilt = 0.0
    h = Q[:, 2]
    if config.refine_table:
        coef, offset, tilt = _fit_table(Q[inside], config)
        if offset or tilt:
            h = (Q[:, 2] - Q[:, 0] * coef[0] - Q[:, 1] * coef[1] - coef[2]) / np.sqrt(
                1.0 + coef[0] ** 2 + coef[1] ** 2)
    return inside & (h > config.table_margin_mm), offset, tilt


def _outliers_and_normals(P: np.ndarray, cfg: PreprocessConfig, origin: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, float]:
    """Inlier mask (statistical outlier removal), unit normals oriented toward ``origin`` and the
    cloud's point spacing (mm)."""
    spacing = estimate_spacing(P)
    cell = cfg.neighbor_cell_factor * max(cfg.voxel_mm, spacing)
    mean_d, N = knn_stats(P, cfg.sor_neighbors, cell)
    mu, sd = float(mean_d.mean()), float(mean_d.std())
    keep = mean_d <= mu + cfg.sor_std_ratio * sd
    to_cam = origin - P
    dot = np.einsum("ij,ij->i", N, to_cam)
    N[dot < 0] *= -1.0
    bad = ~np.any(N != 0, axis=1)  # fewer than 2 neighbours: face the camera
    if bad.any():
        N[bad] = unit(to_cam[bad])
    if cfg.max_view_angle_deg < 90.0:
        # veil / flying pixels: a "surface" seen edge-on (its normal across the line of sight) is the
        # mixed-pixel streak along the rays at a depth edge; a real surface there gives no return
        cos = np.abs(dot) / np.linalg.norm(to_cam, axis=1)
        keep &= cos >= np.cos(np.deg2rad(cfg.max_view_angle_deg))
    return keep, N, spacing


def preprocess_view(cloud: Cloud, object_to_camera: np.ndarray | None, config: PreprocessConfig = _DEFAULT,
                    *, camera_origin=(0.0, 0.0, 0.0)) -> ViewResult:
    """Preprocess one capture in its camera frame.

    Steps, in the order set by ``config.order`` (default ``downsample_first``): crop cylinder
    about the turntable axis and table plane removal (object frame), voxel downsampling,
    statistical outlier removal and PCA normals (one neighbour search), normals oriented
    toward the camera.

    Parameters
    ----------
    cloud : Cloud
        One capture, points (N, 3) mm in the camera frame (non-finite rows are ignored).
    object_to_camera : ndarray, shape (4, 4), or None
        Turntable calibration; ``None`` skips the crop and the table removal (the input must
        then be segmented already).
    config : PreprocessConfig
    camera_origin : array-like, shape (3,)
        Where the camera sits in the cloud's frame (the origin for a capture).

    Returns
    -------
    ViewResult
    """
    t0 = time.perf_counter()
    P = np.asarray(cloud.points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(None, f"a view must be an (N, 3) point array, got shape {P.shape}")
    if object_to_camera is None and not np.isfinite(P).all():  # the crop test rejects NaN by itself
        P = P[np.isfinite(P).all(axis=1)]
    origin = np.asarray(camera_origin, dtype=np.float64).reshape(3)
    n = {"raw": int(len(P))}
    offset = tilt = 0.0
    if object_to_camera is not None:
        T = check_rigid(object_to_camera, None, "object_to_camera")
        m, offset, tilt = crop_mask(P, T, config)
        P = P[m]
    n["cropped"] = int(len(P))
    if len(P) < 3:
        raise InputError(None, f"only {len(P)} points are left inside the crop volume: check object_to_camera "
                         "and the crop settings (crop_radius_mm, crop_z_max_mm)")
    t1 = time.perf_counter()
    if config.order == "downsample_first":
        P, _, _ = voxel_downsample(P, config.voxel_mm)
        n["downsampled"] = int(len(P))
        t2 = time.perf_counter()
        keep, N, spacing = _outliers_and_normals(P, config, origin)
        P, N = P[keep], N[keep]
        t3 = time.perf_counter()
        n["inliers"] = int(len(P))
        times = {"crop": t1 - t0, "downsample": t2 - t1, "outliers_normals": t3 - t2}
    else:
        keep, N, spacing = _outliers_and_normals(P, config, origin)
        P, N = P[keep], N[keep]
        t2 = time.perf_counter()
        P, N, _ = voxel_downsample(P, config.voxel_mm, N)
        t3 = time.perf_counter()
        n["downsampled"] = n["inliers"] = int(len(P))
        times = {"crop": t1 - t0, "outliers_normals": t2 - t1, "downsample": t3 - t2}
    times["total"] = time.perf_counter() - t0
    return ViewResult(Cloud(P, N), n, times, offset, tilt, spacing)
