"""Checkerboard detection in an organized capture and the board's pose in the camera frame.

Board frame (used by every calibration here): origin at the inner corner next to the board's
black outer corner square, x along the ``cols`` inner corners, y along the ``rows``, both in
the printed face; z = x × y points *into* the board (away from a camera that sees the printed
face), as OpenCV's camera calibration puts it. Corner k = i * cols + j lies at
``(j * square_mm, i * square_mm, 0)`` (``batloc.types.Board.object_points``).

The image corners come from OpenCV (``findChessboardCorners`` + ``cornerSubPix``); their
order is made canonical (not mirrored; origin at the black corner square) so that a board
seen from different angles gets the same frame. Boards whose corner squares cannot tell the
orientation apart (``cols + rows`` even, or square boards) are flagged ``ambiguous``; the
calibrations then resolve the 180° (or 90°) turn from the motion.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..transforms import apply, kabsch
from ..types import Board
from ._config import BoardConfig

log = logging.getLogger(__name__)

__all__ = ["BoardDetection", "detect_board", "fit_pinhole", "fit_board_pose", "board_symmetries", "reorient"]


@dataclass(frozen=True)
class BoardDetection:
    """One checkerboard found in one capture.

    Attributes
    ----------
    file : Path or None
        The capture it came from.
    corners_px : ndarray, shape (N, 2)
        Sub-pixel image corners (x, y) in canonical order (N = cols * rows).
    corners_camera : ndarray, shape (N, 3), mm
        The corners lifted to 3D in the camera frame (NaN where the lift failed).
    inliers : ndarray of bool, shape (N,)
        Corners used for the pose (valid lift, consistent with a rigid board).
    board_to_camera : ndarray, shape (4, 4)
        Board frame -> camera frame.
    residual_mm : float
        RMS distance of the inlier corners to the fitted board model (mm).
    ambiguous : bool
        The board's orientation (a 180° or 90° turn about its normal) could not be told
        from the corner squares' colours; see :func:`board_symmetries`.
    lift : str
        How the corners were lifted: ``"pinhole-plane"``, ``"ray-plane"`` or ``"bilinear"``.
    """

    file: Path | None
    corners_px: np.ndarray
    corners_camera: np.ndarray
    inliers: np.ndarray
    board_to_camera: np.ndarray
    residual_mm: float
    ambiguous: bool
    lift: str

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


# --------------------------------------------------------------------------- orientation
def board_symmetries(board: Board) -> list[np.ndarray]:
    """Corner permutations that map the board's grid onto itself without mirroring.

    Returns index arrays ``perm`` (each shape (N,)) such that ``corners[perm]`` is the same
    board seen with its frame turned 180° (and 90°/270° for a square grid) about its normal;
    the identity comes first.
    """
    cols, rows = board.inner_corners
    idx = np.arange(cols * rows).reshape(rows, cols)
    perms = [idx.ravel(), idx[::-1, ::-1].ravel()]
    if cols == rows:
        perms += [np.rot90(idx, 1).ravel(), np.rot90(idx, -1).ravel()]
    return perms


def _sample_gray(gray: np.ndarray, pts: np.ndarray) -> float:
    """Mean gray level at image points (M, 2) inside the image (bilinear); NaN if none inside."""
    from scipy.ndimage import map_coordinates

    h, w = gray.shape
    inside = (pts[:, 0] >= 0) & (pts[:, 0] <= w - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= h - 1)
    if not inside.any():
        return float("nan")
    vals = map_coordinates(gray, [pts[inside, 1], pts[inside, 0]], order=1)
    return float(vals.mean())


def _canonical_order(C: np.ndarray, gray: np.ndarray) -> tuple[np.ndarray, bool]:
    """Make OpenCV's corner grid (rows, cols, 2) canonical; returns (grid, ambiguous)."""
    import cv2

    rows, cols = C.shape[:2]
    # 1. not mirrored: in the image (x right, y down) the cols direction turns clockwise into
    #    the rows direction when the printed face is seen from the front.
    d1 = (C[:, -1] - C[:, 0]).mean(axis=0)
    d2 = (C[-1, :] - C[0, :]).mean(axis=0)
    if d1[0] * d2[1] - d1[1] * d2[0] < 0:
        C = C[:, ::-1]
    # 2. origin at the black outer corner square.
    jj, ii = np.meshgrid(np.arange(cols, dtype=float), np.arange(rows, dtype=float))
    grid = np.column_stack([jj.ravel(), ii.ravel()])
    H, _ = cv2.findHomography(grid, C.reshape(-1, 2).astype(float), 0)
    if H is None:
        return C, True
    off = np.stack(np.meshgrid(np.linspace(-0.25, 0.25, 5), np.linspace(-0.25, 0.25, 5)), -1)
    off = off.reshape(-1, 2)

    gray_f = gray.astype(np.float32)

    def gray_at(cx, cy):
        p = np.column_stack([off[:, 0] + cx, off[:, 1] + cy, np.ones(len(off))]) @ H.T
        return _sample_gray(gray_f, p[:, :2] / p[:, 2:3])

    g_a = gray_at(-0.5, -0.5)
    g_d = gray_at(cols - 0.5, rows - 0.5)
    g_b = gray_at(cols - 0.5, -0.5)
    g_c = gray_at(-0.5, rows - 0.5)
    g = np.array([g_a, g_b, g_c, g_d])
    if not np.all(np.isfinite(g)):
        return C, True
    contrast = g.max() - g.min()
    if contrast < 20.0 or (rows + cols) % 2 == 0 or rows == cols:
        return C, True
    if abs(g_a - g_d) < 0.5 * contrast:
        return C, True
    if g_a > g_d:
        C = C[::-1, ::-1]
    return C, False


# --------------------------------------------------------------------------- image corners
def _find_corners(gray: np.ndarray, board: Board, cfg: BoardConfig) -> np.ndarray | None:
    """Sub-pixel corners, shape (rows, cols, 2), in OpenCV's order; None when not found."""
    import cv2

    cols, rows = board.inner_corners
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(gray, (cols, rows), flags=flags)
    if not found or corners is None or len(corners) != cols * rows:
        found, corners = cv2.findChessboardCorners(
            gray, (cols, rows), flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not found or corners is None or len(corners) != cols * rows:
            return None
    C = corners.reshape(rows, cols, 2).astype(np.float32)
    spacing = min(np.linalg.norm(np.diff(C, axis=1), axis=2).min(),
                  np.linalg.norm(np.diff(C, axis=0), axis=2).min())
    win = int(max(2, min(cfg.subpix_max_win_px, 0.4 * spacing)))
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 60, 1e-4)
    C = cv2.cornerSubPix(gray, C.reshape(-1, 1, 2), (win, win), (-1, -1), crit)
    return C.reshape(rows, cols, 2).astype(float)


# --------------------------------------------------------------------------- lifting to 3D
def fit_pinhole(xyz: np.ndarray, max_points: int = 40000, region: tuple[int, int, int, int] | None = None
                ) -> tuple[np.ndarray, float]:
    """Fit a distortion-free pinhole to an organized cloud (pixel (u, v) sees ``xyz[v, u]``).

    Parameters
    ----------
    xyz : ndarray, shape (H, W, 3), mm, NaN where no return
    max_points : int
        At most this many pixels (evenly subsampled) enter the fit.
    region : (u0, v0, u1, v1), optional
        Fit only the pixels ``u0 <= u < u1``, ``v0 <= v < v1`` (e.g. around the board).

    Returns
    -------
    K : ndarray, shape (3, 3)
        Intrinsics with pixel centres at integer coordinates (OpenCV's convention).
    rms_px : float
        Reprojection RMS of the capture's points (inf when too few points).
    """
    h, w = xyz.shape[:2]
    u0, v0, u1, v1 = (0, 0, w, h) if region is None else region
    u0, v0, u1, v1 = max(0, u0), max(0, v0), min(w, u1), min(h, v1)
    sub = xyz[v0:v1, u0:u1]
    valid = np.isfinite(sub).all(axis=2) & (sub[..., 2] > 0)
    v, u = np.nonzero(valid)
    u, v = u + u0, v + v0
    if len(u) < 100:
        return np.eye(3), float("inf")
    if len(u) > max_points:
        sel = np.linspace(0, len(u) - 1, max_points).astype(int)
        u, v = u[sel], v[sel]
    P = xyz[v, u]
    a, b = P[:, 0] / P[:, 2], P[:, 1] / P[:, 2]
    one = np.ones_like(a)
    (fx, cx), *_ = np.linalg.lstsq(np.column_stack([a, one]), u.astype(float), rcond=None)
    (fy, cy), *_ = np.linalg.lstsq(np.column_stack([b, one]), v.astype(float), rcond=None)
    res = np.hypot(fx * a + cx - u, fy * b + cy - v)
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return K, float(np.sqrt(np.mean(res**2)))


def _bilinear(xyz: np.ndarray, uv: np.ndarray, min_valid: int) -> np.ndarray:
    """Bilinear interpolation of ``xyz`` (H, W, C) at points (N, 2) over valid neighbours."""
    h, w = xyz.shape[:2]
    u0 = np.floor(uv[:, 0]).astype(int)
    v0 = np.floor(uv[:, 1]).astype(int)
    fu, fv = uv[:, 0] - u0, uv[:, 1] - v0
    acc = np.zeros((len(uv), xyz.shape[2]))
    wsum = np.zeros(len(uv))
    count = np.zeros(len(uv), dtype=int)
    for du, dv, wt in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)),
                       (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        uu, vv = u0 + du, v0 + dv
        inb = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
        val = np.full((len(uv), xyz.shape[2]), np.nan)
        val[inb] = xyz[vv[inb], uu[inb]]
        ok = np.isfinite(val).all(axis=1)
        acc[ok] += wt[ok, None] * val[ok]
        wsum[ok] += wt[ok]
        count += ok
    out = np.full((len(uv), xyz.shape[2]), np.nan)
    good = (count >= min_valid) & (wsum > 1e-9)
    out[good] = acc[good] / wsum[good, None]
    return out


def _local_planes(xyz: np.ndarray, uv: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planes fitted to the valid points in a (2r+1)^2 window around each corner.

    Returns centroids (N, 3), unit normals (N, 3) and the number of points used (N,).
    """
    h, w = xyz.shape[:2]
    du, dv = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1))
    uu = np.rint(uv[:, 0]).astype(int)[:, None] + du.ravel()[None]
    vv = np.rint(uv[:, 1]).astype(int)[:, None] + dv.ravel()[None]
    inb = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    P = np.full(uu.shape + (3,), np.nan)
    P[inb] = xyz[vv[inb], uu[inb]]
    wgt = np.isfinite(P).all(axis=2).astype(float)
    P = np.nan_to_num(P)
    for _ in range(2):  # fit, then refit without the points far off the plane
        n_pts = wgt.sum(axis=1)
        c = (wgt[..., None] * P).sum(axis=1) / np.maximum(n_pts, 1)[:, None]
        D = (P - c[:, None]) * np.sqrt(wgt)[..., None]
        cov = np.einsum("nmi,nmj->nij", D, D)
        _, vecs = np.linalg.eigh(cov)
        n = vecs[:, :, 0]
        dist = np.abs(np.einsum("nmi,ni->nm", P - c[:, None], n))
        with np.errstate(all="ignore"):
            med = np.nan_to_num(np.nanmedian(np.where(wgt > 0, dist, np.nan), axis=1))
        keep = dist <= np.maximum(4.0 * 1.4826 * med, 1e-6)[:, None]
        wgt = wgt * keep
    return c, n, wgt.sum(axis=1).astype(int)


def _lift(xyz: np.ndarray, uv: np.ndarray, cfg: BoardConfig) -> tuple[np.ndarray, str]:
    """Lift image corners (N, 2) to camera-frame points (N, 3) (NaN where it fails)."""
    if cfg.lift == "bilinear":
        return _bilinear(xyz, uv, min_valid=3), "bilinear"
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    pad = 0.25 * (hi - lo) + 10
    K, rms = fit_pinhole(xyz, region=(int(lo[0] - pad[0]), int(lo[1] - pad[1]),
                                      int(hi[0] + pad[0]) + 1, int(hi[1] + pad[1]) + 1))
    if rms <= cfg.pinhole_max_rms_px:
        rays = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1],
                                np.ones(len(uv))])
        how = "pinhole-plane"
    else:
        norm = np.linalg.norm(xyz, axis=2, keepdims=True)
        rays = _bilinear(xyz / np.where(norm > 0, norm, np.nan), uv, min_valid=1)
        how = "ray-plane"
    c, n, n_pts = _local_planes(xyz, uv, cfg.plane_window_px)
    denom = np.einsum("ni,ni->n", rays, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.einsum("ni,ni->n", c, n) / denom
    out = rays * s[:, None]
    bad = (n_pts < 6) | ~np.isfinite(s) | (s <= 0) | (np.abs(denom) < 1e-3 * np.linalg.norm(rays, axis=1))
    out[bad] = np.nan
    return out, how


# --------------------------------------------------------------------------- pose
def fit_board_pose(model: np.ndarray, lifted: np.ndarray, cfg: BoardConfig
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust Kabsch fit of the board model (N, 3) to lifted corners (N, 3) (NaN = missing).

    Returns ``(board_to_camera (4, 4), inliers (N,) bool, rms_mm)``; inliers is all False
    when fewer than 3 valid corners exist.
    """
    valid = np.isfinite(lifted).all(axis=1)
    inl = valid.copy()
    if inl.sum() < 3:
        return np.eye(4), np.zeros(len(model), bool), float("inf")
    T = np.eye(4)
    for _ in range(4):
        T = kabsch(model[inl], lifted[inl])
        d = np.full(len(model), np.inf)
        d[valid] = np.linalg.norm(apply(T, model[valid]) - lifted[valid], axis=1)
        thr = max(cfg.outlier_floor_mm, cfg.outlier_sigmas * np.median(d[inl]) / 1.54)
        new = valid & (d <= thr)
        if new.sum() < 3 or np.array_equal(new, inl):
            break
        inl = new
    rms = float(np.sqrt(np.mean(d[inl] ** 2)))
    return T, inl, rms


def detect_board(xyz: np.ndarray, rgb: np.ndarray, board: Board, *, config: BoardConfig | None = None,
                 path: str | Path | None = None) -> BoardDetection:
    """Find the checkerboard in one organized capture and fit its pose in the camera frame.

    Parameters
    ----------
    xyz : ndarray, shape (H, W, 3), mm, camera frame, NaN where no return
    rgb : ndarray, shape (H, W, 3), uint8
    board : batloc.types.Board
    config : BoardConfig, optional
    path : str or Path, optional
        The capture's file, named in errors.

    Returns
    -------
    BoardDetection

    Raises
    ------
    InputError
        The board is not found in the image, or too few of its corners lift to 3D
        consistently (naming ``path``).
    """
    import cv2

    cfg = config or BoardConfig()
    cols, rows = board.inner_corners
    rgb = np.asarray(rgb)
    gray = cv2.cvtColor(np.ascontiguousarray(rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY) \
        if rgb.ndim == 3 else np.asarray(rgb, dtype=np.uint8)
    C = _find_corners(gray, board, cfg)
    if C is None:
        raise InputError(path, f"checkerboard with {cols}x{rows} inner corners not found in the rgb "
                         "image (check inner_corners in captures.json, the lighting and that the "
                         "whole board is in view)")
    C, ambiguous = _canonical_order(C, gray)
    uv = C.reshape(-1, 2)
    lifted, how = _lift(np.asarray(xyz, dtype=float), uv, cfg)
    model = board.object_points()
    T, inl, rms = fit_board_pose(model, lifted, cfg)
    need = max(4, int(np.ceil(cfg.min_inlier_fraction * len(model))))
    if inl.sum() < need:
        raise InputError(path, f"only {int(inl.sum())} of {len(model)} board corners have consistent "
                         f"3D points (need {need}): too many holes in the capture's xyz near the board")
    if ambiguous:
        log.debug("%s: board orientation ambiguous from colours", path)
    return BoardDetection(None if path is None else Path(path), uv, lifted, inl, T, rms, ambiguous, how)


def reorient(det: BoardDetection, perm: np.ndarray, board: Board, config: BoardConfig | None = None
             ) -> BoardDetection:
    """The same detection with its corners renumbered by ``perm`` (one of
    :func:`board_symmetries`) and the pose refitted: the board frame turned about its normal."""
    from dataclasses import replace

    cfg = config or BoardConfig()
    lifted = det.corners_camera[perm]
    T, inl, rms = fit_board_pose(board.object_points(), lifted, cfg)
    return replace(det, corners_px=det.corners_px[perm], corners_camera=lifted, inliers=inl,
                   board_to_camera=T, residual_mm=rms)
