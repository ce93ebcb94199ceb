"""Numbers that say metres are refused with a message that says so (issue 13): calibrations,
support points, hand-eye flange poses. Thresholds: ``batloc.io._checks`` and docs/conventions.md."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from batloc import io
from batloc.cli import main
from batloc.errors import InputError
from batloc.transforms import make_transform, rot_z

# a camera 0.92 m from the table axis and about 1.1 m from the robot base, written in metres
O2C_M = make_transform(rot_z(30.0)[:3, :3], [0.06, 0.4, 0.83])
C2R_M = make_transform(rot_z(-50.0)[:3, :3], [0.6, -0.65, 0.65])


def _calib(tmp_path, **mats):
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps({"units": "mm", **{k: np.asarray(v).tolist() for k, v in mats.items()}}))
    return p


def _mm(T):
    T = np.array(T, dtype=float)
    T[:3, 3] *= 1000.0
    return T


@pytest.mark.parametrize("key,T", [("object_to_camera", O2C_M), ("camera_to_robot", C2R_M)])
def test_calibration_in_metres_refused(tmp_path, key, T):
    p = _calib(tmp_path, **{key: T})
    with pytest.raises(InputError, match="looks like metres") as e:
        io.read_calibration(p)
    msg = str(e.value)
    assert msg.startswith(str(p)) and key in msg and "\n" not in msg
    ok = io.read_calibration(_calib(tmp_path, **{key: _mm(T)}))  # the same cell in mm is read
    np.testing.assert_allclose(getattr(ok, key), _mm(T))


def test_calibration_identity_passes_and_close_camera_warns(tmp_path, caplog):
    cal = io.read_calibration(_calib(tmp_path, camera_to_robot=np.eye(4)))  # a declared identity frame
    np.testing.assert_allclose(cal.camera_to_robot, np.eye(4))
    close = make_transform(np.eye(3), [0.0, 0.0, 120.0])  # 120 mm: no structured-light camera works there
    with caplog.at_level(logging.WARNING, logger="batloc.io"):
        io.read_calibration(_calib(tmp_path, object_to_camera=close, camera_to_robot=make_transform(np.eye(3),
                                                                                                   [60.0, 0, 0])))
    text = caplog.text
    assert "object_to_camera is only 120.0 mm" in text and "camera_to_robot is only 60.0 mm" in text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="batloc.io"):
        io.read_calibration(_calib(tmp_path, object_to_camera=_mm(O2C_M), camera_to_robot=_mm(C2R_M)))
    assert not caplog.text


@pytest.mark.parametrize("text,ok", [
    ("id,x,y,z\na,0.01,0.02,0.10\nb,0.32,0.05,0.11\nc,0.15,0.2,0.11\n", False),  # 0.31 across: metres
    ("id,x,y,z\na,0.12,0.05,0.11\n", False),  # one point, 0.12 from the origin
    ("id,x,y,z\na,0,0,0\n", True),  # one point at the CAD origin
    ("id,x,y,z\na,0,0,0\nb,3,0,0\n", True),  # 3 mm apart: millimetres
    ("id,x,y,z\na,120,40,30\n", True),
])
def test_points_in_metres_refused(tmp_path, text, ok):
    p = tmp_path / "points.csv"
    p.write_text(text)
    if ok:
        assert len(io.read_points(p).ids) >= 1
        return
    with pytest.raises(InputError, match="looks like metres") as e:
        io.read_points(p)
    assert str(e.value).startswith(str(p))


def _flange_poses(scale=1.0, n=6):
    rng = np.random.default_rng(3)
    out = []
    for k in range(n):
        R = rot_z(40.0 * k)[:3, :3] @ np.linalg.qr(rng.normal(size=(3, 3)))[0]
        R *= np.sign(np.linalg.det(R))
        out.append(make_transform(R, (np.array([600.0, 0.0, 300.0]) + rng.uniform(-60, 60, 3)) * scale))
    return out


def _captures_folder(tmp_path, poses):
    """A hand-eye captures folder whose index is what is tested (the captures are never opened)."""
    folder = tmp_path / "caps"
    folder.mkdir(exist_ok=True)
    names = [f"capture_{k:02d}.npz" for k in range(len(poses))]
    for n in names:
        (folder / n).write_bytes(b"x")
    (folder / "captures.json").write_text(json.dumps({"board": {"inner_corners": [9, 6], "square_mm": 20.0},
                                                      "files": names, "flange_to_robot": [T.tolist() for T in poses]}))
    return folder


def test_flange_poses_in_metres_one_line(tmp_path):
    folder = _captures_folder(tmp_path, _flange_poses(1e-3))
    with pytest.raises(InputError, match="looks like metres") as e:
        io.read_captures(folder)
    assert str(e.value).startswith(str(folder / "captures.json")) and len(str(e.value)) < 300
    folder = _captures_folder(tmp_path, _flange_poses(1.0))
    assert len(io.read_captures(folder).flange_to_robot) == 6


def test_fit_hand_eye_refuses_flange_in_metres():
    from batloc.calibration import fit_hand_eye

    poses = _flange_poses(1e-3)
    with pytest.raises(InputError, match="looks like metres"):
        fit_hand_eye([None] * len(poses), poses, io.Board((9, 6), 20.0, 3.0))


def test_cli_hand_eye_in_metres_exit_2(tmp_path, capsys):
    folder = _captures_folder(tmp_path, _flange_poses(1e-3))
    code = main(["calibrate", "hand-eye", str(folder), "--out", str(tmp_path / "c.json")])
    err = capsys.readouterr().err
    lines = [l for l in err.splitlines() if l.strip()]
    assert code == 2 and len(lines) == 1 and "looks like metres" in lines[0] and len(lines[0]) < 300, err
    assert not (tmp_path / "c.json").exists()


def test_write_together_interrupted_while_placing_restores(tmp_path, monkeypatch):
    """Ctrl-C between two renames: what was placed is taken back, the previous outputs return."""
    import os

    import batloc.io._atomic as atomic

    f, d, g = tmp_path / "r.json", tmp_path / "report", tmp_path / "new.csv"
    f.write_text("old json")
    d.mkdir()
    (d / "index.html").write_text("old report")
    real, calls = os.replace, []

    def flaky(a, b):
        calls.append(b)
        if Path(b) == g:  # the third output's rename
            raise KeyboardInterrupt
        real(a, b)

    monkeypatch.setattr(atomic.os, "replace", flaky)

    def write_dir(p):
        p.mkdir()
        (p / "index.html").write_text("new report")

    with pytest.raises(KeyboardInterrupt):
        io.write_together([(f, lambda p: p.write_text("new json")), (d, write_dir), (g, lambda p: p.write_text("x"))])
    assert f.read_text() == "old json" and (d / "index.html").read_text() == "old report"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json", "report"]
    monkeypatch.setattr(atomic.os, "replace", real)
    io.write_together([(f, lambda p: p.write_text("new json")), (d, write_dir), (g, lambda p: p.write_text("x"))])
    assert f.read_text() == "new json" and (d / "index.html").read_text() == "new report" and g.read_text() == "x"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.csv", "r.json", "report"]
