"""Checkerboard detection, canonical orientation, lifting to 3D and pose (synthetic captures)."""
from __future__ import annotations

import numpy as np
import pytest

from batloc.calibration import BoardConfig, detect_board
from batloc.calibration._board import board_symmetries, fit_pinhole
from batloc.errors import InputError
from batloc.io import Board
from batloc.transforms import kabsch, make_transform, rotation_error_deg, translation_error

from _calib_synth import K_DEFAULT, look_at, render_capture

BOARD = Board((9, 6), 20.0, 3.0)


def _facing_pose(in_plane_deg: float, tilt_deg: float = 20.0, board=BOARD) -> np.ndarray:
    """board_to_camera: the board ~600 mm ahead, printed face toward the camera, turned in plane."""
    from scipy.spatial.transform import Rotation

    cols, rows = board.inner_corners
    centre_b = np.array([(cols - 1) * board.square_mm / 2, (rows - 1) * board.square_mm / 2, 0])
    R = Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix() @ \
        Rotation.from_euler("z", in_plane_deg, degrees=True).as_matrix()
    return make_transform(R, np.array([10.0, -5.0, 600.0]) - R @ centre_b)


@pytest.mark.parametrize("in_plane", [0.0, 90.0, 180.0, 270.0, 35.0])
def test_pose_and_canonical_orientation(in_plane):
    rng = np.random.default_rng(int(in_plane))
    T = _facing_pose(in_plane)
    xyz, rgb = render_capture(BOARD, T, rng)
    det = detect_board(xyz, rgb, BOARD)
    assert not det.ambiguous
    assert det.lift == "pinhole-plane"
    assert det.n_inliers == 54
    # the same physical frame whatever the board's turn in the image (a wrong order is >= 90° off)
    assert rotation_error_deg(det.board_to_camera, T) < 0.05
    assert translation_error(det.board_to_camera, T) < 0.1
    assert det.residual_mm < 0.2


def test_bilinear_lift_is_noisier_but_close():
    rng = np.random.default_rng(1)
    T = _facing_pose(10.0)
    xyz, rgb = render_capture(BOARD, T, rng, noise_mm=0.3)
    plane = detect_board(xyz, rgb, BOARD)
    bil = detect_board(xyz, rgb, BOARD, config=BoardConfig(lift="bilinear"))
    assert bil.lift == "bilinear"
    assert translation_error(bil.board_to_camera, T) < 0.5
    assert rotation_error_deg(bil.board_to_camera, T) < 0.3
    assert plane.residual_mm < bil.residual_mm  # the local plane averages the depth noise


def test_ray_plane_lift_without_pinhole():
    """A capture whose pixels do not follow a pinhole (ray-interpolated lift) still fits well."""
    rng = np.random.default_rng(2)
    T = _facing_pose(0.0)
    xyz, rgb = render_capture(BOARD, T, rng)
    det = detect_board(xyz, rgb, BOARD, config=BoardConfig(pinhole_max_rms_px=1e-9))
    assert det.lift == "ray-plane"
    assert rotation_error_deg(det.board_to_camera, T) < 0.1
    assert translation_error(det.board_to_camera, T) < 0.2


def test_robust_to_holes_and_bad_depth():
    rng = np.random.default_rng(3)
    T = _facing_pose(20.0)
    xyz, rgb = render_capture(BOARD, T, rng)
    clean = detect_board(xyz, rgb, BOARD)
    xyz = xyz.copy()
    uv = np.rint(clean.corners_px).astype(int)
    for k in (0, 7, 30):  # no returns around three corners
        u, v = uv[k]
        xyz[v - 6:v + 7, u - 6:u + 7] = np.nan
    for k in (12, 40):  # a spike (multipath) near two corners
        u, v = uv[k]
        xyz[v - 5:v + 6, u - 5:u + 6] *= 1.02
    det = detect_board(xyz, rgb, BOARD)
    assert not det.inliers[[0, 7, 30, 12, 40]].any()
    assert det.n_inliers == 49
    assert rotation_error_deg(det.board_to_camera, T) < 0.05
    assert translation_error(det.board_to_camera, T) < 0.1


def test_board_not_found_names_the_file(tmp_path):
    rng = np.random.default_rng(4)
    xyz, rgb = render_capture(BOARD, _facing_pose(0.0), rng)
    with pytest.raises(InputError, match=r"capture_07\.npz: checkerboard with 9x6"):
        detect_board(xyz, np.full_like(rgb, 128), BOARD, path=tmp_path / "capture_07.npz")
    with pytest.raises(InputError, match="not found"):  # wrong inner_corners in captures.json
        detect_board(xyz, rgb, Board((10, 7), 20.0), path="x.npz")


def test_too_few_3d_corners_is_an_input_error():
    rng = np.random.default_rng(5)
    xyz, rgb = render_capture(BOARD, _facing_pose(0.0), rng)
    xyz = xyz.copy()
    xyz[:, : xyz.shape[1] // 2 + 40] = np.nan
    with pytest.raises(InputError, match="consistent 3D points"):
        detect_board(xyz, rgb, BOARD, path="cap.npz")


def test_symmetric_board_is_flagged_ambiguous():
    board = Board((8, 6), 20.0)
    rng = np.random.default_rng(6)
    T = _facing_pose(0.0, board=board)
    xyz, rgb = render_capture(board, T, rng)
    det = detect_board(xyz, rgb, board)
    assert det.ambiguous
    # up to the board's own symmetry the pose is right
    perms = board_symmetries(board)
    assert len(perms) == 2
    Q = board.object_points()
    errs = [rotation_error_deg(det.board_to_camera, T @ kabsch(Q[p], Q)) for p in perms]
    assert min(errs) < 0.05


def test_fit_pinhole_recovers_intrinsics():
    rng = np.random.default_rng(7)
    xyz, _ = render_capture(BOARD, _facing_pose(0.0), rng, supersample=1)
    K, rms = fit_pinhole(xyz)
    assert rms < 0.05
    np.testing.assert_allclose(K, K_DEFAULT, atol=0.05)
    # a camera pose helper sanity check: look_at gives a rigid transform looking along +z
    C2W = look_at([0, 0, 0], [0, 0, 5], up=(0, -1, 0))
    np.testing.assert_allclose(C2W[:3, 2], [0, 0, 1])


def test_no_returns_on_black_squares():
    """Structured light often gets no return from the black squares: the plane lift still
    finds every corner from the white squares around it; the bilinear lift loses them."""
    rng = np.random.default_rng(8)
    T = _facing_pose(20.0, tilt_deg=35.0)
    xyz, rgb = render_capture(BOARD, T, rng)
    xyz = xyz.copy()
    xyz[rgb[..., 0] < 90] = np.nan
    det = detect_board(xyz, rgb, BOARD)
    assert det.n_inliers == 54
    assert rotation_error_deg(det.board_to_camera, T) < 0.05
    assert translation_error(det.board_to_camera, T) < 0.1
    try:
        bil = detect_board(xyz, rgb, BOARD, config=BoardConfig(lift="bilinear"))
    except InputError as e:  # too few corners left
        assert "consistent 3D points" in str(e)
    else:
        assert bil.n_inliers < 45
