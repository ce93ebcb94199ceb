"""Turntable calibration on synthetic captures with truth; bad input; the CLI."""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from batloc.calibration import TurntableConfig, calibrate_turntable, detect_board, fit_turntable
from batloc.calibration._board import board_symmetries, reorient
from batloc.cli import main
from batloc.errors import InputError, RejectedError
from batloc.io import Board, read_calibration, read_captures
from batloc.transforms import rotation_error_deg, translation_error

from _calib_synth import turntable_scene, write_folder


@pytest.fixture(scope="module")
def scene():
    board, caps, angles, O2C, B2O = turntable_scene(seed=0)
    dets = [detect_board(x, r, board) for x, r in caps]
    return board, caps, angles, O2C, B2O, dets


@pytest.fixture(scope="module")
def folder(scene, tmp_path_factory):
    board, caps, angles, *_ = scene
    d = tmp_path_factory.mktemp("tt") / "turntable"
    write_folder(d, board, caps, angles_deg=angles)
    return d


def _axis_err_deg(a, O2C):
    return float(np.degrees(np.arccos(np.clip(a @ O2C[:3, 2], -1, 1))))


def test_turntable_accuracy(scene):
    board, caps, angles, O2C, B2O, dets = scene
    tt = fit_turntable(dets, angles, board)
    assert _axis_err_deg(tt.axis_camera, O2C) < 0.02
    assert rotation_error_deg(tt.object_to_camera, O2C) < 0.03
    assert translation_error(tt.object_to_camera, O2C) < 0.1
    assert rotation_error_deg(tt.board_to_object, B2O) < 0.05
    np.testing.assert_allclose(tt.point_on_axis_camera, tt.object_to_camera[:3, 3])
    assert tt.residual_mm < 0.15 and tt.per_capture_residual_mm.shape == (len(angles),)
    assert tt.n_used == len(angles) and tt.n_corners == 54 * len(angles)
    assert 0 < tt.axis_std_deg < 0.02
    assert tt.tilt_deg < 0.05
    # contract's object frame: x toward the camera centre, horizontal; origin on the axis
    cam_in_obj = np.linalg.inv(tt.object_to_camera)[:3, 3]
    assert abs(cam_in_obj[1]) < 1e-6 and cam_in_obj[0] > 0


def test_three_captures_suffice(scene):
    board, caps, angles, O2C, B2O, dets = scene
    tt = fit_turntable(dets[::2], angles[::2], board)
    assert _axis_err_deg(tt.axis_camera, O2C) < 0.05


def test_ambiguous_orientation_is_resolved_from_the_angles(scene):
    board, caps, angles, O2C, B2O, dets = scene
    flip = board_symmetries(board)[1]
    mixed = [replace(reorient(d, flip, board), ambiguous=True) if k % 2 else replace(d, ambiguous=True)
             for k, d in enumerate(dets)]
    tt = fit_turntable(mixed, angles, board)
    assert _axis_err_deg(tt.axis_camera, O2C) < 0.02
    assert translation_error(tt.object_to_camera, O2C) < 0.1


def test_symmetric_board_at_quarter_turns():
    """An 8 x 6 board (no colour-defined origin) at 90° steps: a 180° renumbering changes the
    turn's sign, not its size, so the resolution must use the signed turn about the table."""
    board, caps, angles, O2C, B2O = turntable_scene(seed=3, angles=(0, 90, 180, 270),
                                                    board=Board((8, 6), 20.0, 3.0))
    dets = [detect_board(x, r, board) for x, r in caps]
    assert all(d.ambiguous for d in dets)
    flip = board_symmetries(board)[1]
    for pattern in ((0, 1, 0, 1), (0, 0, 1, 1), (1, 0, 0, 1)):
        mixed = [reorient(d, flip, board) if f else d for d, f in zip(dets, pattern)]
        tt = fit_turntable(mixed, angles, board)
        assert _axis_err_deg(tt.axis_camera, O2C) < 0.03
        assert translation_error(tt.object_to_camera, O2C) < 0.15


def test_bad_angles(scene):
    board, caps, angles, O2C, B2O, dets = scene
    with pytest.raises(InputError, match="negate angles_deg"):
        fit_turntable(dets, [-a for a in angles], board)
    wrong = list(angles)
    wrong[3] += 20.0
    dets_f = [replace(d, file=Path(f"capture_{k:02d}.npz")) for k, d in enumerate(dets)]
    with pytest.raises(InputError, match=r"capture_03\.npz: the board turned by"):
        fit_turntable(dets_f, wrong, board)
    with pytest.raises(InputError, match="at least 3 table angles"):
        fit_turntable(dets[:2], angles[:2], board)
    with pytest.raises(InputError, match="repeats a table angle"):
        fit_turntable(dets[:3], [0.0, 360.0, 60.0], board)
    from batloc.calibration.turntable import _initial_axis

    with pytest.raises(InputError, match="half turns alone"):  # (after the consistency check)
        _initial_axis(dets[:3], np.array([0.0, 180.0, 1.0]), None)
    with pytest.raises(InputError, match="span only"):
        fit_turntable(dets[:3], [0.0, 5.0, 10.0], board)
    with pytest.raises(InputError, match="3 detections but 4 angles"):
        fit_turntable(dets[:3], angles[:4], board)


def test_implausible_residual_is_rejected(scene):
    board, caps, angles, O2C, B2O, dets = scene
    # a board 5 % larger than captures.json says: the corners cannot fit the model
    with pytest.raises(RejectedError, match="RMS residual"):
        fit_turntable(dets, angles, Board(board.inner_corners, board.square_mm * 1.05, 3.0))


def test_calibrate_turntable_from_folder_and_cli(folder, scene, tmp_path, capsys):
    board, caps, angles, O2C, B2O, dets = scene
    tt = calibrate_turntable(read_captures(folder))
    assert _axis_err_deg(tt.axis_camera, O2C) < 0.02
    assert [p.name for p in tt.files] == [f"capture_{k:02d}.npz" for k in range(len(angles))]
    out = tmp_path / "c.json"
    assert main(["calibrate", "turntable", str(folder), "--out", str(out)]) == 0
    cal = read_calibration(out)
    assert cal.camera_to_robot is None
    np.testing.assert_allclose(cal.object_to_camera, tt.object_to_camera, atol=1e-9)
    assert json.loads(out.read_text())["turntable_calibration"]["n_captures"] == len(angles)


def test_cli_bad_input_is_one_line_exit_2(folder, tmp_path, capsys):
    out = tmp_path / "c.json"
    assert main(["calibrate", "turntable", str(tmp_path / "nope"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    # a capture file missing
    bad = tmp_path / "bad"
    bad.mkdir()
    d = json.loads((folder / "captures.json").read_text())
    for f in d["files"][:-1]:
        (bad / f).write_bytes((folder / f).read_bytes())
    (bad / "captures.json").write_text(json.dumps(d))
    assert main(["calibrate", "turntable", str(bad), "--out", str(out)]) == 2
    assert "missing" in capsys.readouterr().err
    # too few angles, inconsistent lengths
    d2 = dict(d, files=d["files"][:2], angles_deg=d["angles_deg"][:2])
    (bad / "captures.json").write_text(json.dumps(d2))
    assert main(["calibrate", "turntable", str(bad), "--out", str(out)]) == 2
    assert "at least 3 table angles" in capsys.readouterr().err
    d3 = dict(d, files=d["files"][:3])
    (bad / "captures.json").write_text(json.dumps(d3))
    assert main(["calibrate", "turntable", str(bad), "--out", str(out)]) == 2
    assert "'angles_deg' has 6 entries but 'files' has 3" in capsys.readouterr().err
    # a capture without the board
    from batloc.io import read_capture, write_capture

    xyz, rgb = read_capture(folder / d["files"][0])
    for f in d["files"][:3]:
        (bad / f).write_bytes((folder / f).read_bytes())
    write_capture(bad / d["files"][1], xyz, np.zeros_like(rgb))
    d4 = dict(d, files=d["files"][:3], angles_deg=d["angles_deg"][:3])
    (bad / "captures.json").write_text(json.dumps(d4))
    assert main(["calibrate", "turntable", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert d["files"][1] in err and "not found" in err
    assert not out.exists()


def test_skip_undetected(folder, scene, tmp_path):
    board, caps, angles, O2C, B2O, dets = scene
    d = tmp_path / "four"
    four = [caps[0], caps[1], (caps[2][0], np.zeros_like(caps[2][1])), caps[3]]
    write_folder(d, board, four, angles_deg=angles[:4])
    out = tmp_path / "c.json"
    assert main(["calibrate", "turntable", str(d), "--out", str(out)]) == 2
    assert main(["calibrate", "turntable", str(d), "--skip-undetected", "--out", str(out)]) == 0
    summary = json.loads(out.read_text())["turntable_calibration"]
    assert summary["n_captures"] == 3 and summary["skipped"][0].endswith("capture_02.npz")
    tt = calibrate_turntable(read_captures(d), config=TurntableConfig(skip_undetected=True))
    assert tt.angles_deg == (angles[0], angles[1], angles[3])
    assert _axis_err_deg(tt.axis_camera, O2C) < 0.05
