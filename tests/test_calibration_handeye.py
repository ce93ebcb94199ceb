"""Eye-to-hand calibration on synthetic captures with truth; bad input; the CLI."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from batloc.calibration import HAND_EYE_METHODS, HandEyeConfig, calibrate_hand_eye, detect_board, fit_hand_eye
from batloc.calibration._board import board_symmetries, reorient
from batloc.calibration._se3 import rotvec_to_matrix
from batloc.cli import main
from batloc.errors import InputError, RejectedError
from batloc.io import Board, read_calibration, read_captures
from batloc.transforms import make_transform, rot_z, rotation_error_deg, translation_error

from _calib_synth import handeye_scene, write_folder


@pytest.fixture(scope="module")
def scene():
    board, caps, poses, C2R, B2F = handeye_scene(seed=1, n_poses=10)
    dets = [replace(detect_board(x, r, board), file=Path(f"capture_{k:02d}.npz"))
            for k, (x, r) in enumerate(caps)]
    return board, caps, poses, C2R, B2F, dets


def test_hand_eye_accuracy_all_methods(scene):
    board, caps, poses, C2R, B2F, dets = scene
    he = fit_hand_eye(dets, poses, board)
    assert he.refined and he.method in HAND_EYE_METHODS
    assert rotation_error_deg(he.camera_to_robot, C2R) < 0.03
    assert translation_error(he.camera_to_robot, C2R) < 0.2
    assert rotation_error_deg(he.board_to_flange, B2F) < 0.05
    assert translation_error(he.board_to_flange, B2F) < 0.2
    assert set(he.per_method) == set(HAND_EYE_METHODS)
    corners = fit_hand_eye(dets, poses, board, config=HandEyeConfig(refine_on="corners"))
    assert rotation_error_deg(corners.camera_to_robot, C2R) < 0.03
    for name, (X, per) in he.per_method.items():
        assert per.shape == (10,)
        assert rotation_error_deg(X, C2R) < 0.2, name
        assert translation_error(X, C2R) < 2.0, name
        # the corner refinement minimises the corner residual: never worse than a closed form
        assert corners.rms_mm <= np.sqrt(np.mean(per**2)) + 1e-9
    assert he.residual_mm.shape == he.residual_rot_deg.shape == (10,)
    assert he.rms_mm < 0.15 and he.residual_rot_deg.max() < 0.05
    assert he.n_used == 10 and he.n_corners == 540
    assert 0 < he.point_std_mm < 0.1 and 0 < he.rot_std_deg < 0.02


def test_refinement_with_robot_pose_errors(scene):
    """Flange poses with 0.2 mm / 0.02° errors (a real robot's): the pose-weighted refinement
    stays at the closed forms' level while the corner refinement lets them leak into X."""
    board, caps, poses, C2R, B2F, dets = scene
    rng = np.random.default_rng(11)
    noisy = [F @ make_transform(rotvec_to_matrix(rng.normal(0, np.deg2rad(0.02), 3)), rng.normal(0, 0.2, 3))
             for F in poses]
    he = fit_hand_eye(dets, noisy, board)
    corners = fit_hand_eye(dets, noisy, board, config=HandEyeConfig(refine_on="corners"))
    park = he.per_method["park"][0]
    err = rotation_error_deg(he.camera_to_robot, C2R)
    assert err < 0.06 and translation_error(he.camera_to_robot, C2R) < 1.0
    assert err < 4 * he.rot_std_deg  # the reported uncertainty covers the robot's errors
    assert err < 2.0 * rotation_error_deg(park, C2R)
    assert 2.0 * err < rotation_error_deg(corners.camera_to_robot, C2R)


def test_single_method_without_refinement(scene):
    board, caps, poses, C2R, B2F, dets = scene
    he = fit_hand_eye(dets, poses, board, method="Park", refine=False)
    assert he.method == "park" and not he.refined and list(he.per_method) == ["park"]
    assert np.isnan(he.point_std_mm) and np.isnan(he.rot_std_deg)
    np.testing.assert_allclose(he.camera_to_robot, he.per_method["park"][0])
    assert rotation_error_deg(he.camera_to_robot, C2R) < 0.2


def test_ambiguous_orientation_is_resolved_from_the_robot_motion(scene):
    board, caps, poses, C2R, B2F, dets = scene
    flip = board_symmetries(board)[1]
    mixed = [replace(reorient(d, flip, board), ambiguous=True) if k % 3 == 1 else replace(d, ambiguous=True)
             for k, d in enumerate(dets)]
    he = fit_hand_eye(mixed, poses, board)
    assert rotation_error_deg(he.camera_to_robot, C2R) < 0.03
    assert translation_error(he.camera_to_robot, C2R) < 0.2


def test_symmetric_board_is_resolved():
    """An 8 x 6 board (no colour-defined origin), renumbered at random: still calibrates."""
    board, caps, poses, C2R, B2F = handeye_scene(seed=4, n_poses=6, board=Board((8, 6), 20.0, 3.0))
    dets = [detect_board(x, r, board) for x, r in caps]
    assert all(d.ambiguous for d in dets)
    flip = board_symmetries(board)[1]
    mixed = [reorient(d, flip, board) if k in (1, 2, 4) else d for k, d in enumerate(dets)]
    for ds in (dets, mixed):
        he = fit_hand_eye(ds, poses, board)
        assert rotation_error_deg(he.camera_to_robot, C2R) < 0.05
        assert translation_error(he.camera_to_robot, C2R) < 0.3


def test_bad_pose_is_rejected_naming_the_file(scene):
    board, caps, poses, C2R, B2F, dets = scene
    bad = list(poses)
    bad[4] = bad[4] @ make_transform(None, [0.0, 0.0, 8.0]) @ rot_z(3.0)
    with pytest.raises(RejectedError, match=r"capture_04\.npz"):
        fit_hand_eye(dets, bad, board)


def test_bad_input(scene):
    board, caps, poses, C2R, B2F, dets = scene
    with pytest.raises(InputError, match="at least 3"):
        fit_hand_eye(dets[:2], poses[:2], board)
    with pytest.raises(InputError, match="unknown hand-eye method"):
        fit_hand_eye(dets, poses, board, method="magic")
    with pytest.raises(InputError, match="4 detections but 5"):
        fit_hand_eye(dets[:4], poses[:5], board)
    # rotations about one axis only (a turntable-like robot motion): degenerate
    one_axis = [poses[0] @ rot_z(a) for a in (0, 20, 40, 60, 80)]
    with pytest.raises(InputError, match="do not spread"):
        fit_hand_eye(dets[:5], one_axis, board)


def test_calibrate_hand_eye_folder_and_cli_merge(scene, tmp_path, capsys):
    board, caps, poses, C2R, B2F, dets = scene
    he_dir = tmp_path / "handeye"
    write_folder(he_dir, board, caps, flange_to_robot=poses)
    he = calibrate_hand_eye(read_captures(he_dir))
    assert rotation_error_deg(he.camera_to_robot, C2R) < 0.03
    # merge into an existing (turntable) calibration file
    O2C = np.linalg.inv(rot_z(10.0) @ make_transform(None, [0, 0, -600.0]))
    first = tmp_path / "first.json"
    first.write_text(json.dumps({"units": "mm", "object_to_camera": O2C.tolist()}))
    out = tmp_path / "c.json"
    assert main(["calibrate", "hand-eye", str(he_dir), "--calibration", str(first), "--out", str(out)]) == 0
    cal = read_calibration(out)
    np.testing.assert_allclose(cal.object_to_camera, O2C)
    np.testing.assert_allclose(cal.camera_to_robot, he.camera_to_robot, atol=1e-9)
    assert "hand_eye_calibration" in cal.extra
    # turntable captures are not eye-to-hand captures
    tt_dir = tmp_path / "tt"
    tt_dir.mkdir()
    d = json.loads((he_dir / "captures.json").read_text())
    d["files"] = [str(Path("..") / "handeye" / f) for f in d["files"][:3]]
    d["angles_deg"] = [0.0, 120.0, 240.0]
    del d["flange_to_robot"]
    (tt_dir / "captures.json").write_text(json.dumps(d))
    assert main(["calibrate", "hand-eye", str(tt_dir), "--out", str(tmp_path / "x.json")]) == 2
    assert "needs flange_to_robot" in capsys.readouterr().err
    assert main(["calibrate", "turntable", str(he_dir), "--out", str(tmp_path / "x.json")]) == 2
    assert "needs angles_deg" in capsys.readouterr().err
    assert main(["calibrate", "hand-eye", str(he_dir), "--method", "nope", "--out",
                 str(tmp_path / "x.json")]) == 2
    assert not (tmp_path / "x.json").exists()
    # inconsistent lengths in captures.json
    d = json.loads((he_dir / "captures.json").read_text())
    d["flange_to_robot"] = d["flange_to_robot"][:-1]
    (he_dir / "captures.json").write_text(json.dumps(d))
    assert main(["calibrate", "hand-eye", str(he_dir), "--out", str(tmp_path / "x.json")]) == 2
    assert "entries but 'files' has" in capsys.readouterr().err


def test_rejected_calibration_exits_3(scene, tmp_path, capsys):
    board, caps, poses, C2R, B2F, dets = scene
    bad = list(poses)
    bad[2] = bad[2] @ make_transform(None, [10.0, 0.0, 0.0])
    d = tmp_path / "he"
    write_folder(d, board, caps, flange_to_robot=bad)
    assert main(["calibrate", "hand-eye", str(d), "--out", str(tmp_path / "c.json")]) == 3
    assert "capture_02.npz" in capsys.readouterr().err
    assert not (tmp_path / "c.json").exists()
