"""write_case writes exactly the contract's `batloc simulate` layout, readable by batloc.io."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from batloc import io
from batloc.cli import main
from batloc.sim import SimConfig, simulate_case, write_case
from batloc.transforms import apply

LAYOUT = {"reference.stl", "points.csv", "views", "scan.ply", "calibration.json", "calibration_captures",
          "truth.csv", "case.json", "fixture.stl"}  # the default cell holds the module with posts


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    cfg = SimConfig(stride=8, calib_stride=6, n_turntable_captures=3, n_handeye_captures=3)
    case = simulate_case(2, config=cfg, kind="prismatic", n_cells=6)
    out = write_case(case, tmp_path_factory.mktemp("case"))
    return case, out


def test_layout_is_exactly_the_contracts(written):
    case, out = written
    assert {p.name for p in out.iterdir()} == LAYOUT
    assert {p.name for p in (out / "calibration_captures").iterdir()} == {"turntable", "handeye"}


def test_files_read_back_equal(written):
    case, out = written
    V, F = io.read_mesh(out / "reference.stl")
    assert len(F) == len(case.reference_mesh[1])
    assert np.allclose(V.min(0), case.reference_mesh[0].min(0), atol=1e-3)
    pts = io.read_points(out / "points.csv")
    assert pts.ids == case.points.ids and pts.paths == case.points.paths
    np.testing.assert_allclose(pts.xyz, case.points.xyz, atol=1e-5)
    np.testing.assert_allclose(pts.normals, case.points.normals, atol=1e-5)
    vs = io.read_views(out / "views")
    assert vs.angles_deg == tuple(a for a, _ in case.views)
    np.testing.assert_allclose(vs.load(3).points, case.views[3][1].points, atol=1e-9)
    np.testing.assert_allclose(io.read_cloud(out / "scan.ply").points, case.scan.points, atol=1e-9)
    cal = io.read_calibration(out / "calibration.json")
    np.testing.assert_allclose(cal.object_to_camera, case.calibration.object_to_camera, atol=1e-12)
    np.testing.assert_allclose(cal.camera_to_robot, case.calibration.camera_to_robot, atol=1e-12)
    tt = io.read_captures(out / "calibration_captures" / "turntable")
    he = io.read_captures(out / "calibration_captures" / "handeye")
    assert len(tt.angles_deg) == 3 and tt.flange_to_robot is None
    assert len(he.flange_to_robot) == 3 and he.angles_deg is None
    xyz, rgb = tt.load(0)
    assert xyz.shape == rgb.shape and rgb.dtype == np.uint8 and np.isnan(xyz).any()
    np.testing.assert_allclose(he.flange_to_robot[1], case.handeye_captures.flange_to_robot[1], atol=1e-9)


def test_truth_csv_and_case_json(written):
    case, out = written
    with open(out / "truth.csv", newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0][:10] == ["id", "robot_x", "robot_y", "robot_z", "camera_x", "camera_y", "camera_z",
                            "object_x", "object_y", "object_z"]
    assert rows[0][10:] == [f"normal_{fr}_{c}" for fr in ("robot", "camera", "object") for c in "xyz"]
    assert [r[0] for r in rows[1:]] == list(case.points.ids)
    T = np.array([[float(v) for v in r[1:10]] for r in rows[1:]])
    cal = io.read_calibration(out / "calibration.json")
    # the three frames agree through the written calibration (robot at table angle 0)
    np.testing.assert_allclose(apply(cal.object_to_camera, T[:, 6:9]), T[:, 3:6], atol=1e-4)
    np.testing.assert_allclose(apply(cal.camera_to_robot, T[:, 3:6]), T[:, 0:3], atol=1e-4)
    d = json.loads((out / "case.json").read_text())
    assert d["seed"] == 2 and d["module"]["kind"] == "prismatic" and len(d["cell_scales"]) == 6
    assert d["stack_length_change_mm"] == pytest.approx(case.deformation.stack_length_change_mm)
    assert set(d["displacement_mm"]) == set(case.points.ids)
    assert set(d["visible"]) == set(case.points.ids)
    assert d["scan_points_within_3mm"] == {pid: int(n) for pid, n in zip(case.truth.ids, case.truth.scan_support)}


def test_cli_simulate(tmp_path, capsys):
    rc = main(["simulate", str(tmp_path / "c"), "--seed", "4", "--kind", "pouch", "--cells", "8",
               "--stride", "10", "--views", "4", "--no-calibration-captures"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "pouch module of 8 cells" in out and len(out.strip().splitlines()) == 1
    assert {p.name for p in (tmp_path / "c").iterdir()} == LAYOUT - {"calibration_captures"}
    assert len(io.read_views(tmp_path / "c" / "views")) == 4


def test_cli_simulate_bad_input(tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "c"), "--kind", "round"]) == 2
    assert "pouch" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "c"), "--stride", "0"]) == 2


def test_render_case_png(written, tmp_path):
    from batloc.render import render_case, render_mesh

    case, _ = written
    p = render_case(case, tmp_path / "case.png", max_points=5000, dpi=40)
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    V, F = case.reference_mesh
    q = render_mesh(V, F, tmp_path / "mesh.png", dpi=30)
    assert q.stat().st_size > 1000
