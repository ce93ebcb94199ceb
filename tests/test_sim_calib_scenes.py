"""Calibration scenes: the checkerboard is found by OpenCV where the true pose projects it."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from batloc.sim import SimConfig, small_case
from batloc.sim._calib_scenes import handeye_scene, turntable_scene
from batloc.transforms import apply, is_rigid, rot_z

CFG = SimConfig(n_turntable_captures=3, n_handeye_captures=3)


@pytest.fixture(scope="module")
def scenes():
    c = small_case(seed=11)
    args = (c.calibration.object_to_camera, c.calibration.camera_to_robot, c.camera, CFG)
    return c, turntable_scene(*args, np.random.default_rng(1)), handeye_scene(*args, np.random.default_rng(2))


def _detect(rgb, board):
    gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    found, corners = cv2.findChessboardCorners(gray, board.inner_corners,
                                               flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not found:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    return cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), crit).reshape(-1, 2)


@pytest.mark.parametrize("which", ["turntable", "handeye"])
def test_board_detected_at_its_true_pose(scenes, which):
    case, tt, he = scenes
    sc = tt if which == "turntable" else he
    K = case.camera.K(sc.stride)
    for (xyz, rgb), b2c in zip(sc.captures, sc.board_to_camera):
        uv = _detect(rgb, sc.board)
        assert uv is not None, f"{which}: checkerboard not found"
        p = apply(b2c, sc.board.object_points())
        true_uv = (p @ K.T)[:, :2] / p[:, 2:3]
        # OpenCV may number the corners from any end (its order need not be right-handed): match as sets
        d, idx = cKDTree(true_uv).query(uv)
        assert len(set(idx)) == len(true_uv)
        err = d.max()
        assert err < 0.5, f"{which}: corner error {err:.2f} px"
        # the organized xyz holds the board's 3D surface at the corner pixels
        r, c = np.round(true_uv[:, ::-1]).astype(int).T
        got = xyz[r, c]
        ok = np.isfinite(got[:, 0])
        assert ok.mean() > 0.9
        assert np.median(np.linalg.norm(got[ok] - p[ok], axis=1)) < 3.0  # < 1 px footprint + noise


def test_true_matrices_are_consistent(scenes):
    case, tt, he = scenes
    o2c = case.calibration.object_to_camera
    for a, b2c in zip(tt.angles_deg, tt.board_to_camera):
        np.testing.assert_allclose(b2c, o2c @ rot_z(a) @ tt.board_to_object, atol=1e-9)
    assert tt.board_to_object[2, 3] == pytest.approx(CFG.board_thickness_mm)  # lies on the table top
    c2r = case.calibration.camera_to_robot
    for f2r, b2c in zip(he.flange_to_robot, he.board_to_camera):
        assert is_rigid(f2r)
        np.testing.assert_allclose(f2r @ he.board_to_flange, c2r @ b2c, atol=1e-6)
    # orientation spread for a well-conditioned hand-eye problem
    normals = np.array([b2c[:3, 2] for b2c in he.board_to_camera])
    assert np.degrees(np.arccos(np.clip(normals @ normals.T, -1, 1))).max() > 10
