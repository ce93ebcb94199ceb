"""Turntable calibration: the rotation axis and ``object_to_camera`` from checkerboard captures.

The board lies on the table; one organized capture per table angle. Per capture the board's
pose in the camera frame is fitted (:func:`batloc.calibration.detect_board`); a first axis
comes from the relative rotations (rotation vectors ≈ axis × Δθ) and a first centre from
``(I - R) c = t`` over all pairs; then one joint least-squares fit of all corners of all
captures refines the axis direction (2 dof), a point on it (2 dof) and the board's pose at
angle 0 (6 dof), with the table angles as given:

    corner_k,i = c + R_axis(θ_k) (B_0 q_i - c)

``object_to_camera`` follows the contract (``p_cam = object_to_camera @ Rz(θ) @ p_obj``) and
docs/conventions.md: z along the axis pointing up (the angles turn right-handed about it),
origin on the axis in the table top's plane (``thickness_mm`` below the board's printed face),
x the horizontal projection of the axis -> camera-centre direction.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import InputError, RejectedError
from ..transforms import apply, invert, make_transform, rotation_about, unit
from ..types import Board, CaptureSet
from ._board import BoardDetection, board_symmetries, reorient
from ._config import TurntableConfig
from ._detect_all import detect_all
from ._lsq import fit_corners
from ._se3 import matrix_to_rotvec, perturb

log = logging.getLogger(__name__)

__all__ = ["TurntableCalibration", "calibrate_turntable", "fit_turntable"]


@dataclass(frozen=True)
class TurntableCalibration:
    """Result of :func:`calibrate_turntable` (mm, degrees).

    Attributes
    ----------
    object_to_camera : ndarray, shape (4, 4)
        Object (turntable) frame at table angle 0 -> camera frame.
    axis_camera : ndarray, shape (3,)
        Unit rotation axis in the camera frame (pointing up, away from the table).
    point_on_axis_camera : ndarray, shape (3,)
        The object frame's origin (on the axis, in the table top's plane), camera frame, mm.
    residual_mm : float
        RMS 3D distance of the corners to the joint model (all captures).
    per_capture_residual_mm : ndarray, shape (K,)
        RMS corner residual of each capture.
    n_used : int
        Captures used (all of them: a bad capture raises an error rather than being dropped).
    n_corners : int
        Corners used in the joint fit.
    axis_std_deg : float
        Standard deviation of the axis direction from the fit's covariance (degrees).
    tilt_deg : float
        Angle between the board's normal and the axis (the board lies flat: ~0).
    board_to_object : ndarray, shape (4, 4)
        The board's pose on the table (board frame -> object frame).
    files : tuple of Path
        The captures used.
    angles_deg : tuple of float
        Their table angles.
    skipped : tuple of Path
        Captures dropped because the board was not found (``skip_undetected`` only).
    """

    object_to_camera: np.ndarray
    axis_camera: np.ndarray
    point_on_axis_camera: np.ndarray
    residual_mm: float
    per_capture_residual_mm: np.ndarray
    n_used: int
    n_corners: int
    axis_std_deg: float
    tilt_deg: float
    board_to_object: np.ndarray
    files: tuple[Path, ...]
    angles_deg: tuple[float, ...]
    skipped: tuple[Path, ...] = ()

    def summary(self) -> dict:
        """JSON-ready figures of merit (for the calibration file and reports)."""
        return {"n_captures": self.n_used, "skipped": [str(p) for p in self.skipped],
                "n_corners": self.n_corners,
                "residual_mm": round(self.residual_mm, 4),
                "per_capture_residual_mm": [round(float(r), 4) for r in self.per_capture_residual_mm],
                "axis_camera": [float(v) for v in self.axis_camera],
                "axis_std_deg": round(self.axis_std_deg, 5), "tilt_deg": round(self.tilt_deg, 4)}


def _wrap(deg):
    return (np.asarray(deg, dtype=float) + 180.0) % 360.0 - 180.0


def _check_angles(angles: np.ndarray, cfg: TurntableConfig, where: Path | None):
    if len(angles) < cfg.min_captures:
        raise InputError(where, f"only {len(angles)} turntable capture(s); at least "
                         f"{cfg.min_captures} table angles are needed")
    a = np.sort(np.mod(angles, 360.0))
    gaps = np.diff(np.concatenate([a, [a[0] + 360.0]]))
    if np.any(gaps[:-1] < 1e-6) or gaps[-1] < 1e-6:
        raise InputError(where, "angles_deg repeats a table angle; give one capture per distinct angle")
    span = 360.0 - gaps.max()
    if span < cfg.min_span_deg:
        raise InputError(where, f"angles_deg span only {span:.1f}°; spread the captures over at "
                         f"least {cfg.min_span_deg:.0f}° of table rotation")


def _up(dets: list[BoardDetection]) -> np.ndarray:
    """The table's upward normal in the camera frame: the board lies flat with its printed
    face (which the camera sees, board z pointing into it) up."""
    return unit(-np.mean([d.board_to_camera[:3, 2] for d in dets], axis=0))


def _turn_deg(Ta: np.ndarray, Tb: np.ndarray, up: np.ndarray) -> float:
    """Signed rotation (degrees, right-hand about ``up``) taking pose ``Ta`` to ``Tb``."""
    return float(np.degrees(matrix_to_rotvec(Tb[:3, :3] @ Ta[:3, :3].T) @ up))


def _resolve_orientation(dets: list[BoardDetection], angles: np.ndarray, board: Board,
                         cfg: TurntableConfig) -> list[BoardDetection]:
    """Pick, for boards whose orientation the colours could not fix, the corner numbering
    whose signed turn from a reference capture matches the table angles (a wrong numbering is
    off by 180° or 90°)."""
    if not any(d.ambiguous for d in dets):
        return dets
    ref = next((i for i, d in enumerate(dets) if not d.ambiguous), 0)
    up = _up(dets)
    perms = board_symmetries(board)
    out = list(dets)
    for k, d in enumerate(dets):
        if k == ref or not d.ambiguous:
            continue
        cands = [reorient(d, p, board, cfg.board) for p in perms]
        errs = [abs(float(_wrap(_turn_deg(dets[ref].board_to_camera, c.board_to_camera, up)
                                - (angles[k] - angles[ref])))) for c in cands]
        out[k] = cands[int(np.argmin(errs))]
    return out


def _check_consistency(dets, angles, cfg: TurntableConfig, where: Path | None):
    """Refuse a capture whose board turn disagrees with ``angles_deg`` (names the file), and
    angles that turn the table clockwise seen from above."""
    K = len(dets)
    up = _up(dets)
    got = np.array([[_turn_deg(dets[k].board_to_camera, dets[l].board_to_camera, up) for l in range(K)]
                    for k in range(K)])
    want = angles[None, :] - angles[:, None]
    off = np.abs(_wrap(got - want))
    if np.all(np.abs(_wrap(got + want))[~np.eye(K, dtype=bool)] <= cfg.max_angle_mismatch_deg) \
            and np.any(off > cfg.max_angle_mismatch_deg):
        raise InputError(where, "with these angles_deg the table turns clockwise seen from above "
                         "(left-handed about the upward axis); the contract's angles are right-handed "
                         "about +z up: negate angles_deg")
    bad = off > cfg.max_angle_mismatch_deg
    if bad.any():
        k = int(np.argmax(bad.sum(axis=1)))
        l = int(np.nonzero(bad[k])[0][0])
        raise InputError(dets[k].file, f"the board turned by {got[l, k]:.1f}° between "
                         f"{dets[l].file.name if dets[l].file else l} and this capture, but angles_deg "
                         f"says {float(_wrap(want[l, k])):.1f}° (wrong angle for this file, or the board "
                         "moved on the table)")


def _initial_axis(dets, angles, where: Path | None) -> tuple[np.ndarray, np.ndarray]:
    """Axis direction (3,) from the relative rotations and a point on it (3,) (camera frame)."""
    num = np.zeros(3)
    den = 0.0
    A, b = [], []
    for k in range(len(dets)):
        for l in range(len(dets)):
            if l == k:
                continue
            d = np.deg2rad(float(_wrap(angles[l] - angles[k])))
            if not (np.deg2rad(3.0) < abs(d) < np.deg2rad(175.0)):
                continue
            T = dets[l].board_to_camera @ invert(dets[k].board_to_camera)
            num += matrix_to_rotvec(T[:3, :3]) * d
            den += d * d
            A.append(np.eye(3) - T[:3, :3])
            b.append(T[:3, 3])
    if den == 0.0 or not np.linalg.norm(num) > 0:
        raise InputError(where, "no two table angles differ by between 3° and 175°; the axis cannot "
                         "be found from half turns alone: add captures at intermediate angles")
    a = unit(num)
    c, *_ = np.linalg.lstsq(np.vstack(A), np.concatenate(b), rcond=None)
    # lstsq's minimum-norm solution is the axis point closest to the camera centre
    return a, c


def _basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    e1 = unit(e1)
    return e1, np.cross(a, e1)


def _joint_fit(dets, angles, board: Board, a0, c0, cfg: TurntableConfig):
    th = np.deg2rad(angles)
    Q = board.object_points()
    e1, e2 = _basis(a0)
    # board at angle 0 from the first capture, turned back about the first axis
    R_back = rotation_about(a0, np.array([-th[0]]))[0]
    B0 = np.eye(4)
    B0[:3, :3] = R_back @ dets[0].board_to_camera[:3, :3]
    B0[:3, 3] = c0 + R_back @ (dets[0].board_to_camera[:3, 3] - c0)
    kk = np.concatenate([np.full(d.n_inliers, k) for k, d in enumerate(dets)])
    ii = np.concatenate([np.nonzero(d.inliers)[0] for d in dets])
    meas = np.concatenate([d.corners_camera[d.inliers] for d in dets])

    def unpack(p):
        a = a0 + p[0] * e1 + p[1] * e2
        a = unit(a)
        c = c0 + p[2] * e1 + p[3] * e2
        return a, c, perturb(B0, p[4:10])

    def residuals(p, kk, ii, meas):
        a, c, B = unpack(p)
        X = apply(B, Q[ii]) - c
        R = rotation_about(a, th)[kk]
        return (np.einsum("mij,mj->mi", R, X) + c - meas).ravel()

    sol, kk, ii, meas = fit_corners(residuals, 10, kk, ii, meas, cfg.board, "turntable")
    p = sol.x
    a, c, B = unpack(p)
    res = sol.fun.reshape(-1, 3)
    dof = max(1, res.size - 10)
    sigma2 = float((res**2).sum() / dof)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * sigma2
        axis_std = float(np.degrees(np.sqrt(cov[0, 0] + cov[1, 1])))
    except np.linalg.LinAlgError:
        axis_std = float("nan")
    per = np.array([np.sqrt(np.mean(np.sum(res[kk == k] ** 2, axis=1))) if np.any(kk == k) else np.inf
                    for k in range(len(dets))])
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    return a, c, B, rms, per, axis_std, len(kk)


def _object_to_camera(a: np.ndarray, c: np.ndarray, B0: np.ndarray, thickness_mm: float) -> np.ndarray:
    """The contract's object frame from the axis (a, c) and the board's pose at angle 0."""
    n = B0[:3, 2]
    top = c + a * ((B0[:3, 3] - c) @ n) / (a @ n)  # axis meets the board's printed face
    o = top - thickness_mm * a
    v = -o  # towards the camera centre
    x = v - (v @ a) * a
    x = unit(x)
    return make_transform(np.column_stack([x, np.cross(a, x), a]), o)


def fit_turntable(detections: list[BoardDetection], angles_deg, board: Board, *,
                  config: TurntableConfig | None = None, folder: str | Path | None = None
                  ) -> TurntableCalibration:
    """Turntable calibration from board detections (one per table angle).

    Parameters
    ----------
    detections : list of BoardDetection, length K >= 3
    angles_deg : sequence of float, length K
        Table angles (right-hand about the upward axis).
    board : batloc.types.Board
    config : TurntableConfig, optional
    folder : str or Path, optional
        Named in errors.

    Raises
    ------
    InputError
        Too few or repeated angles, too short an arc, a capture whose motion disagrees with
        its angle, or angles that turn the wrong way.
    RejectedError
        Implausible residual (overall or per capture) or a tilted board.
    """
    cfg = config or TurntableConfig()
    angles = np.asarray(angles_deg, dtype=float)
    where = None if folder is None else Path(folder)
    if len(detections) != len(angles):
        raise InputError(where, f"{len(detections)} detections but {len(angles)} angles")
    _check_angles(angles, cfg, where)
    dets = _resolve_orientation(list(detections), angles, board, cfg)
    _check_consistency(dets, angles, cfg, where)
    a0, c0 = _initial_axis(dets, angles, where)
    if a0 @ _up(dets) <= 0:  # cannot happen after the consistency check; kept as a guard
        raise InputError(where, "the table axis points down from the board: negate angles_deg")
    a, c, B0, rms, per, axis_std, n_corners = _joint_fit(dets, angles, board, a0, c0, cfg)
    O2C = _object_to_camera(a, c, B0, board.thickness_mm)
    tilt = float(np.degrees(np.arccos(np.clip(-B0[:3, 2] @ a, -1.0, 1.0))))
    reasons = []
    label = str(where) if where is not None else "turntable captures"
    if rms > cfg.max_rms_mm:
        reasons.append(f"{label}: turntable fit RMS residual {rms:.3f} mm exceeds {cfg.max_rms_mm} mm")
    for k in np.nonzero(per > cfg.max_capture_rms_mm)[0]:
        name = dets[k].file if dets[k].file is not None else f"capture {k}"
        reasons.append(f"{name}: RMS residual {per[k]:.3f} mm exceeds {cfg.max_capture_rms_mm} mm "
                       "(wrong angle, or the board moved)")
    if tilt > cfg.max_tilt_deg:
        reasons.append(f"{label}: the board is tilted {tilt:.1f}° from the table plane (must lie flat)")
    if reasons:
        raise RejectedError(reasons)
    log.info("turntable: %d captures, RMS %.3f mm, axis std %.4f°", len(dets), rms, axis_std)
    return TurntableCalibration(
        object_to_camera=O2C, axis_camera=a, point_on_axis_camera=O2C[:3, 3].copy(),
        residual_mm=rms, per_capture_residual_mm=per, n_used=len(dets), n_corners=n_corners,
        axis_std_deg=axis_std, tilt_deg=tilt, board_to_object=invert(O2C) @ B0,
        files=tuple(d.file for d in dets if d.file is not None),
        angles_deg=tuple(float(x) for x in angles))


def calibrate_turntable(captures: CaptureSet, *, config: TurntableConfig | None = None
                        ) -> TurntableCalibration:
    """Turntable calibration from a captures folder (board on the table, one capture per angle).

    Parameters
    ----------
    captures : batloc.types.CaptureSet
        From :func:`batloc.io.read_captures`; must give ``angles_deg``.
    config : TurntableConfig, optional

    Returns
    -------
    TurntableCalibration

    Raises
    ------
    InputError
        Not a turntable captures folder, a capture unreadable or without the board (naming
        the file), too few / badly spread angles.
    RejectedError
        The fit's residual is implausible.
    """
    cfg = config or TurntableConfig()
    if captures.angles_deg is None:
        raise InputError(captures.folder / "captures.json", "gives flange_to_robot (eye-to-hand "
                         "captures); the turntable calibration needs angles_deg")
    _check_angles(np.asarray(captures.angles_deg, float), cfg, captures.folder / "captures.json")
    used, dets, skipped = detect_all(captures, cfg.board, skip_undetected=cfg.skip_undetected)
    angles = [captures.angles_deg[i] for i in used]
    res = fit_turntable(dets, angles, captures.board, config=cfg, folder=captures.folder)
    return replace(res, skipped=tuple(skipped))
