"""Eye-to-hand calibration: the fixed camera's pose in the robot base frame.

The checkerboard is fixed to the robot flange; one organized capture per robot pose
(``flange_to_robot`` in ``captures.json``). With ``X = camera_to_robot`` and
``Y = board_to_flange`` every pose k gives ``X B_k = F_k Y`` (``B_k`` = board_to_camera from
the capture, ``F_k`` = flange_to_robot): the AX = XB problem. OpenCV's closed forms
(``cv2.calibrateHandEye``: Tsai, Park, Horaud, Andreff, Daniilidis; given the inverted robot
poses, robot -> flange, as eye-to-hand needs) give a first X; Y is then the mean of
``F_k^-1 X B_k``; a non-linear least-squares fit over X and Y (12 dof) refines them. By
default it minimises the per-pose discrepancies of ``X B_k = F_k Y`` (rotation and board-centre
translation, each weighted by its own RMS, re-estimated), which stays right when the robot's
poses have errors of their own; ``HandEyeConfig(refine_on="corners")`` minimises the 3D corner
residuals in the camera frame instead (best only with exact robot poses: with 0.2 mm / 0.02°
pose noise it is ~3x worse in rotation than the pose form, see bench/results/calibration.md).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import InputError, RejectedError
from ..io._checks import check_flange_units
from ..transforms import invert, make_transform, project_to_so3
from ..types import Board, CaptureSet
from ._board import BoardDetection, board_symmetries, reorient
from ._config import HandEyeConfig
from ._detect_all import detect_all
from ._lsq import fit_corners
from ._se3 import matrix_to_rotvec, mean_pose, perturb

log = logging.getLogger(__name__)

__all__ = ["HandEyeCalibration", "calibrate_hand_eye", "fit_hand_eye", "HAND_EYE_METHODS"]

#: Closed-form methods, in OpenCV's names.
HAND_EYE_METHODS = ("tsai", "park", "horaud", "andreff", "daniilidis")


@dataclass(frozen=True)
class HandEyeCalibration:
    """Result of :func:`calibrate_hand_eye` (mm, degrees).

    Attributes
    ----------
    camera_to_robot : ndarray, shape (4, 4)
        Camera frame -> robot base frame.
    board_to_flange : ndarray, shape (4, 4)
        Board frame (see ``batloc.calibration._board``) -> flange frame.
    method : str
        The closed-form method whose solution seeded the result.
    per_method : dict
        ``{name: (camera_to_robot (4, 4), per-pose RMS corner residual (K,) mm)}`` for every
        closed-form method run (before refinement; NaN residuals where a method failed).
    residual_rot_deg : ndarray, shape (K,)
        Per pose: angle between the measured board rotation and the model's ``X^-1 F_k Y``.
    residual_mm : ndarray, shape (K,)
        Per pose: RMS 3D corner residual (camera frame).
    rms_mm : float
        RMS corner residual over all poses.
    refined : bool
        Whether the non-linear refinement ran.
    n_used : int
        Poses used.
    n_corners : int
        Corners used in the final fit.
    rot_std_deg : float
        Standard deviation of the camera's rotation from the refinement's covariance (degrees;
        NaN without refinement).
    point_std_mm : float
        Standard deviation of a point at the centre of the captured working volume mapped into
        the robot frame by ``camera_to_robot`` (mm; NaN without refinement).
    files : tuple of Path
        The captures used.
    skipped : tuple of Path
        Captures dropped because the board was not found (``skip_undetected`` only).
    """

    camera_to_robot: np.ndarray
    board_to_flange: np.ndarray
    method: str
    per_method: dict
    residual_rot_deg: np.ndarray
    residual_mm: np.ndarray
    rms_mm: float
    refined: bool
    n_used: int
    n_corners: int
    rot_std_deg: float
    point_std_mm: float
    files: tuple[Path, ...]
    skipped: tuple[Path, ...] = ()

    def summary(self) -> dict:
        """JSON-ready figures of merit (for the calibration file and reports)."""
        return {"n_poses": self.n_used, "skipped": [str(p) for p in self.skipped],
                "n_corners": self.n_corners, "method": self.method,
                "refined": self.refined, "rms_mm": round(self.rms_mm, 4),
                "rot_std_deg": round(self.rot_std_deg, 5), "point_std_mm": round(self.point_std_mm, 4),
                "residual_mm": [round(float(r), 4) for r in self.residual_mm],
                "residual_rot_deg": [round(float(r), 4) for r in self.residual_rot_deg],
                "per_method_rms_mm": {k: round(float(np.sqrt(np.nanmean(v[1] ** 2))), 4)
                                      for k, v in self.per_method.items()}}


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(matrix_to_rotvec(R))))


def _check_spread(poses: np.ndarray, cfg: HandEyeConfig, where: Path | None):
    if len(poses) < cfg.min_poses:
        raise InputError(where, f"only {len(poses)} robot pose(s); eye-to-hand needs at least "
                         f"{cfg.min_poses} with rotations about different axes")
    R = poses[:, :3, :3]
    rel = np.einsum("lij,kjm->klim", R, np.swapaxes(R, 1, 2))  # R_l R_k^T, robot frame
    iu = np.triu_indices(len(poses), 1)
    v = matrix_to_rotvec(rel[iu])
    ang = np.linalg.norm(v, axis=1)
    big = ang >= np.deg2rad(cfg.min_rotation_deg)
    spread = 0.0
    if big.sum() >= 2:
        U = v[big] / ang[big, None]
        G = np.clip(np.abs(U @ U.T), 0.0, 1.0)
        spread = float(np.degrees(np.arccos(G.min())))
    if spread < cfg.min_axis_spread_deg:
        raise InputError(where, f"the robot poses' rotations do not spread (largest angle between "
                         f"rotation axes {spread:.1f}°, need {cfg.min_axis_spread_deg:.0f}° between "
                         f"motions of at least {cfg.min_rotation_deg:.0f}°): tilt the flange about "
                         "different axes")


def _screw(M: np.ndarray) -> tuple[float, float]:
    """Screw invariants of a rigid motion (4, 4): rotation angle (degrees) and the translation
    along its axis (mm; 0 for rotations under 1°, whose axis is ill-defined)."""
    v = matrix_to_rotvec(M[:3, :3])
    a = float(np.linalg.norm(v))
    pitch = float(v @ M[:3, 3] / a) if a > np.deg2rad(1.0) else 0.0
    return float(np.degrees(a)), pitch


def _resolve_orientation(dets: list[BoardDetection], poses: np.ndarray, board: Board,
                         cfg: HandEyeConfig) -> list[BoardDetection]:
    """For boards whose orientation the colours could not fix: the corner numbering whose
    motions match the robot's. ``X B_k B_l^-1 X^-1 = F_k F_l^-1``, so both motions share their
    screw invariants (rotation angle and translation along the axis); a wrongly numbered board
    breaks them."""
    if not any(d.ambiguous for d in dets):
        return dets
    perms = board_symmetries(board)
    out = list(dets)
    fixed = [i for i, d in enumerate(dets) if not d.ambiguous] or [0]
    for k, d in enumerate(dets):
        if k in fixed:
            continue
        cands = [reorient(d, p, board, cfg.board) for p in perms]
        errs = []
        for c in cands:
            e = 0.0
            for l in fixed:
                ang_f, pitch_f = _screw(poses[k] @ invert(poses[l]))
                ang_b, pitch_b = _screw(c.board_to_camera @ invert(out[l].board_to_camera))
                e += abs(ang_f - ang_b) + abs(pitch_f - pitch_b)  # 1° ~ 1 mm
            errs.append(e)
        out[k] = cands[int(np.argmin(errs))]
        fixed.append(k)
    return out


def _corner_arrays(dets: list[BoardDetection]):
    kk = np.concatenate([np.full(d.n_inliers, k) for k, d in enumerate(dets)])
    ii = np.concatenate([np.nonzero(d.inliers)[0] for d in dets])
    meas = np.concatenate([d.corners_camera[d.inliers] for d in dets])
    return kk, ii, meas


def _predict(X, Y, poses, Q, kk, ii):
    """Corners predicted in the camera frame: X^-1 F_k Y q_i, shape (M, 3)."""
    M = invert(X)[None] @ poses @ Y[None]  # (K, 4, 4) board_to_camera per pose
    return np.einsum("mij,mj->mi", M[kk, :3, :3], Q[ii]) + M[kk, :3, 3]


def _per_pose(X, Y, poses, dets, Q, kk, ii, meas):
    r = np.linalg.norm(_predict(X, Y, poses, Q, kk, ii) - meas, axis=1)
    K = len(dets)
    per = np.array([np.sqrt(np.mean(r[kk == k] ** 2)) if np.any(kk == k) else np.inf for k in range(K)])
    rot = np.array([_angle_deg((X @ d.board_to_camera)[:3, :3].T @ (F @ Y)[:3, :3])
                    for d, F in zip(dets, poses)])
    return per, rot, r


def _closed_form(method: str, dets, poses) -> np.ndarray:
    import cv2

    flag = getattr(cv2, f"CALIB_HAND_EYE_{method.upper()}")
    R2F = invert(poses)  # robot -> flange ("gripper2base" of the eye-in-hand formulation)
    R, t = cv2.calibrateHandEye(
        [T[:3, :3] for T in R2F], [T[:3, 3].reshape(3, 1) for T in R2F],
        [d.board_to_camera[:3, :3] for d in dets], [d.board_to_camera[:3, 3].reshape(3, 1) for d in dets],
        method=flag)
    R, t = np.asarray(R, dtype=float), np.asarray(t, dtype=float).ravel()
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        raise ValueError(f"{method} gave a non-finite solution")
    if np.linalg.det(R) < 0.5 or not np.allclose(R.T @ R, np.eye(3), atol=1e-3):
        raise ValueError(f"{method} gave no rotation (det {np.linalg.det(R):.3g}): inconsistent poses")
    return make_transform(project_to_so3(R), t)


def _board_to_flange(X, dets, poses) -> np.ndarray:
    return mean_pose(np.stack([invert(F) @ X @ d.board_to_camera for d, F in zip(dets, poses)]))


def _uncertainty(sol, X_lin: np.ndarray, p_cam: np.ndarray) -> tuple[float, float]:
    """Standard deviations from a least-squares fit over ``perturb(X_lin, p[:6])``: of X's
    rotation (degrees) and of a camera-frame point ``p_cam`` mapped into the robot frame (mm)."""
    J, r = sol.jac, sol.fun
    dof = max(1, r.size - J.shape[1])
    try:
        cov = np.linalg.inv(J.T @ J) * float(r @ r) / dof
    except np.linalg.LinAlgError:
        return float("nan"), float("nan")
    q = X_lin[:3, :3] @ p_cam
    Jp = np.hstack([-np.array([[0, -q[2], q[1]], [q[2], 0, -q[0]], [-q[1], q[0], 0]]), np.eye(3)])
    rot = float(np.degrees(np.sqrt(max(np.trace(cov[:3, :3]), 0.0))))
    return rot, float(np.sqrt(max(np.trace(Jp @ cov[:6, :6] @ Jp.T), 0.0)))


def _refine_corners(X0, Y0, poses, Q, kk, ii, meas, cfg: HandEyeConfig, p_cam):
    """Least squares over X and Y of the 3D corner residuals (camera frame, mm).

    Returns X, Y and the uncertainty of :func:`_uncertainty` (optimistic: it takes the
    corners as independent, which robot pose errors make them not)."""
    def residuals(p, kk, ii, meas):
        return (_predict(perturb(X0, p[:6]), perturb(Y0, p[6:]), poses, Q, kk, ii) - meas).ravel()

    sol, kk, ii, meas = fit_corners(residuals, 12, kk, ii, meas, cfg.board, "hand-eye")
    return perturb(X0, sol.x[:6]), perturb(Y0, sol.x[6:]), _uncertainty(sol, X0, p_cam)


def _pose_residuals(X, Y, B, poses, qc):
    """Per pose: rotation vector (rad) and displacement of the board centre ``qc`` (mm) of the
    discrepancy ``(X B_k)^-1 F_k Y`` (identity when the pose fits), shapes (K, 3) and (K, 3)."""
    E = invert(X[None] @ B) @ poses @ Y[None]
    return matrix_to_rotvec(E[:, :3, :3]), np.einsum("kij,j->ki", E[:, :3, :3], qc) + E[:, :3, 3] - qc


def _refine_poses(X0, Y0, B, poses, qc, p_cam, rounds: int = 3):
    """Least squares over X and Y of the per-pose rotation and translation discrepancies, each
    weighted by its own RMS (re-estimated each round): robot pose errors, which the corner
    residuals cannot model, then do not leak from the translations into the rotation.

    Returns X, Y and the uncertainty of :func:`_uncertainty`."""
    from scipy.optimize import least_squares

    X, Y = X0, Y0
    for _ in range(rounds):
        rv, tq = _pose_residuals(X, Y, B, poses, qc)
        s_r = max(float(np.sqrt(np.mean(rv**2))), 1e-7)
        s_t = max(float(np.sqrt(np.mean(tq**2))), 1e-5)
        Xs, Ys = X, Y

        def residuals(p, Xs=Xs, Ys=Ys, s_r=s_r, s_t=s_t):  # this round's values, bound explicitly
            rv, tq = _pose_residuals(perturb(Xs, p[:6]), perturb(Ys, p[6:]), B, poses, qc)
            return np.concatenate([(rv / s_r).ravel(), (tq / s_t).ravel()])

        sol = least_squares(residuals, np.zeros(12), x_scale="jac", method="lm", xtol=1e-12, ftol=1e-12)
        X, Y = perturb(Xs, sol.x[:6]), perturb(Ys, sol.x[6:])
    return X, Y, _uncertainty(sol, Xs, p_cam)


def fit_hand_eye(detections: list[BoardDetection], flange_to_robot, board: Board, *,
                 method: str = "all", refine: bool = True, config: HandEyeConfig | None = None,
                 folder: str | Path | None = None) -> HandEyeCalibration:
    """Eye-to-hand calibration from board detections and the robot's flange poses.

    Parameters
    ----------
    detections : list of BoardDetection, length K
    flange_to_robot : sequence of ndarray (4, 4), length K
        Flange frame -> robot base frame at each capture (mm).
    board : batloc.types.Board
    method : {"all", "tsai", "park", "horaud", "andreff", "daniilidis"}
        Closed-form seed; ``"all"`` runs every method and seeds from the lowest residual.
    refine : bool
        Run the non-linear refinement (``config.refine_on`` says of what).
    config : HandEyeConfig, optional
    folder : str or Path, optional
        Named in errors.

    Raises
    ------
    InputError
        Unknown method, inconsistent lengths, flange poses in metres, too few poses or no rotation
        spread.
    RejectedError
        Implausible residual (overall RMS, a pose's RMS, or a pose's rotation residual).
    """
    import cv2

    cfg = config or HandEyeConfig()
    where = None if folder is None else Path(folder)
    m = method.lower()
    if m != "all" and m not in HAND_EYE_METHODS:
        raise InputError(None, f"unknown hand-eye method {method!r}; use all or one of "
                         f"{', '.join(HAND_EYE_METHODS)}")
    poses = np.stack([np.asarray(F, dtype=float) for F in flange_to_robot])
    if len(detections) != len(poses):
        raise InputError(where, f"{len(detections)} detections but {len(poses)} flange_to_robot poses")
    check_flange_units(where, poses)
    _check_spread(poses, cfg, where)
    dets = _resolve_orientation(list(detections), poses, board, cfg)
    Q = board.object_points()
    kk, ii, meas = _corner_arrays(dets)
    per_method = {}
    for name in (HAND_EYE_METHODS if m == "all" else (m,)):
        try:
            X = _closed_form(name, dets, poses)
        except (ValueError, np.linalg.LinAlgError, cv2.error) as e:
            log.warning("hand-eye %s failed: %s", name, e)
            per_method[name] = (np.full((4, 4), np.nan), np.full(len(dets), np.nan))
            continue
        per, _, _ = _per_pose(X, _board_to_flange(X, dets, poses), poses, dets, Q, kk, ii, meas)
        per_method[name] = (X, per)
    scores = {k: float(np.sqrt(np.mean(v[1] ** 2))) for k, v in per_method.items()
              if np.all(np.isfinite(v[1]))}
    if not scores:
        raise RejectedError([f"{where or 'hand-eye captures'}: every closed-form hand-eye method failed"])
    best = min(scores, key=scores.get)
    X = per_method[best][0]
    Y = _board_to_flange(X, dets, poses)
    cols, rows = board.inner_corners
    qc = np.array([(cols - 1) / 2, (rows - 1) / 2, 0.0]) * board.square_mm
    B = np.stack([d.board_to_camera for d in dets])
    p_cam = (B[:, :3, :3] @ qc + B[:, :3, 3]).mean(axis=0)  # centre of the working volume
    std = (float("nan"), float("nan"))
    if refine and cfg.refine_on == "corners":
        X, Y, std = _refine_corners(X, Y, poses, Q, kk, ii, meas, cfg, p_cam)
    elif refine:
        X, Y, std = _refine_poses(X, Y, B, poses, qc, p_cam)
    per, rot, r = _per_pose(X, Y, poses, dets, Q, kk, ii, meas)
    rms = float(np.sqrt(np.mean(r**2)))
    label = str(where) if where is not None else "hand-eye captures"
    reasons = []
    if rms > cfg.max_rms_mm:
        reasons.append(f"{label}: hand-eye RMS corner residual {rms:.3f} mm exceeds {cfg.max_rms_mm} mm")
    for k in range(len(dets)):
        name = dets[k].file if dets[k].file is not None else f"pose {k}"
        if per[k] > cfg.max_pose_rms_mm:
            reasons.append(f"{name}: RMS residual {per[k]:.3f} mm exceeds {cfg.max_pose_rms_mm} mm "
                           "(wrong flange_to_robot for this capture?)")
        if rot[k] > cfg.max_rot_residual_deg:
            reasons.append(f"{name}: rotation residual {rot[k]:.3f}° exceeds {cfg.max_rot_residual_deg}°")
    if reasons:
        raise RejectedError(reasons)
    log.info("hand-eye: %d poses, seed %s, RMS %.3f mm", len(dets), best, rms)
    return HandEyeCalibration(
        camera_to_robot=X, board_to_flange=Y, method=best, per_method=per_method,
        residual_rot_deg=rot, residual_mm=per, rms_mm=rms, refined=refine, n_used=len(dets),
        n_corners=len(kk), rot_std_deg=std[0], point_std_mm=std[1],
        files=tuple(d.file for d in dets if d.file is not None))


def calibrate_hand_eye(captures: CaptureSet, method: str = "all", *, refine: bool = True,
                       config: HandEyeConfig | None = None) -> HandEyeCalibration:
    """Eye-to-hand calibration from a captures folder (board on the flange, one robot pose per
    capture).

    Parameters
    ----------
    captures : batloc.types.CaptureSet
        From :func:`batloc.io.read_captures`; must give ``flange_to_robot``.
    method : {"all", "tsai", "park", "horaud", "andreff", "daniilidis"}
    refine : bool
    config : HandEyeConfig, optional

    Returns
    -------
    HandEyeCalibration

    Raises
    ------
    InputError
        Not an eye-to-hand captures folder, a capture unreadable or without the board (naming
        the file), too few poses or no rotation spread.
    RejectedError
        The calibration's residual is implausible.
    """
    cfg = config or HandEyeConfig()
    idx = captures.folder / "captures.json"
    if captures.flange_to_robot is None:
        raise InputError(idx, "gives angles_deg (turntable captures); eye-to-hand needs flange_to_robot")
    if len(captures.flange_to_robot) != len(captures.files):
        raise InputError(idx, f"{len(captures.flange_to_robot)} flange_to_robot poses but "
                         f"{len(captures.files)} files")
    if method.lower() != "all" and method.lower() not in HAND_EYE_METHODS:
        raise InputError(None, f"unknown hand-eye method {method!r}; use all or one of "
                         f"{', '.join(HAND_EYE_METHODS)}")
    check_flange_units(idx, captures.flange_to_robot)  # a CaptureSet built in code, not read
    _check_spread(np.stack(captures.flange_to_robot), cfg, idx)
    used, dets, skipped = detect_all(captures, cfg.board, skip_undetected=cfg.skip_undetected)
    poses = [captures.flange_to_robot[i] for i in used]
    res = fit_hand_eye(dets, poses, captures.board, method=method, refine=refine, config=cfg,
                       folder=captures.folder)
    return replace(res, skipped=tuple(skipped))
