"""Every reader's error path, and round trips of every writer."""
import json

import numpy as np
import pytest

from batloc import io
from batloc.errors import InputError


@pytest.fixture
def box_points(rng):
    return rng.uniform([-100, -50, 0], [100, 50, 120], size=(500, 3))


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".xyz"])
def test_cloud_roundtrip(tmp_path, box_points, ext):
    n = np.tile([0.0, 0.0, 1.0], (len(box_points), 1))
    p = tmp_path / f"c{ext}"
    io.write_cloud(p, io.Cloud(box_points, n))
    c = io.read_cloud(p)
    np.testing.assert_allclose(c.points, box_points, atol=1e-5)
    np.testing.assert_allclose(c.normals, n, atol=1e-5)
    assert not list(tmp_path.glob(".*"))  # no temporary left behind
    assert p.stat().st_mode & 0o044  # readable by others, like any file the user writes


def test_missing_empty_and_garbage(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        io.read_cloud(tmp_path / "nope.ply")
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        io.read_cloud(tmp_path / "empty.ply")
    (tmp_path / "text.ply").write_text("hello, I am not a point cloud\n")
    with pytest.raises(InputError, match="not a .ply"):
        io.read_cloud(tmp_path / "text.ply")
    (tmp_path / "text.pcd").write_text("hello\n1 2 3\n")
    with pytest.raises(InputError, match="text.pcd"):
        io.read_cloud(tmp_path / "text.pcd")
    (tmp_path / "bad.xyz").write_text("1 2 a\n")
    with pytest.raises(InputError, match="bad.xyz"):
        io.read_cloud(tmp_path / "bad.xyz")
    (tmp_path / "c.las").write_text("1 2 3\n")
    with pytest.raises(InputError, match="unsupported"):
        io.read_cloud(tmp_path / "c.las")


def test_truncated_ply(tmp_path, box_points):
    p = tmp_path / "c.ply"
    io.write_cloud(p, box_points)
    data = p.read_bytes()
    header_end = data.index(b"end_header") + len(b"end_header\n")
    (tmp_path / "t.ply").write_bytes(data[: header_end + 10])
    with pytest.raises(InputError, match="t.ply"):
        io.read_cloud(tmp_path / "t.ply")


def test_too_many_points_refused(tmp_path, box_points):
    for ext in (".ply", ".pcd", ".xyz"):
        p = tmp_path / f"c{ext}"
        io.write_cloud(p, box_points)
        with pytest.raises(InputError, match=rf"c\{ext}.*has 500 points, more than the 499"):
            io.read_cloud(p, max_points=499)
        assert len(io.read_cloud(p, max_points=500)) == 500


def test_truncated_pcd(tmp_path, box_points):
    p = tmp_path / "c.pcd"
    io.write_cloud(p, box_points)
    data = p.read_bytes()
    (tmp_path / "t.pcd").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated"):
        io.read_cloud(tmp_path / "t.pcd")


def test_nan_rows_dropped_or_error(tmp_path, box_points, caplog):
    pts = box_points.copy()
    pts[:7] = np.nan
    pts[7, 1] = np.inf
    p = tmp_path / "n.xyz"
    np.savetxt(p, pts)
    with caplog.at_level("WARNING"):
        c = io.read_cloud(p)
    assert len(c) == len(pts) - 8
    assert "dropped 8" in caplog.text
    np.savetxt(p, np.full((4, 3), np.nan))
    with pytest.raises(InputError, match="NaN"):
        io.read_cloud(p)


def test_metres_refused(tmp_path, box_points):
    p = tmp_path / "m.ply"
    io.write_cloud(p, box_points / 1000.0)
    with pytest.raises(InputError, match="metres"):
        io.read_cloud(p)
    q = tmp_path / "u.ply"
    q.write_text("ply\nformat ascii 1.0\ncomment units: m\nelement vertex 2\nproperty float x\n"
                 "property float y\nproperty float z\nend_header\n0 0 0\n100 100 100\n")
    with pytest.raises(InputError, match="metres"):
        io.read_cloud(q)


def test_mesh_roundtrip_and_errors(tmp_path):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(100, 50, 30)
    V, F = np.asarray(m.vertices), np.asarray(m.triangles)
    for ext in (".stl", ".obj", ".ply"):
        io.write_mesh(tmp_path / f"m{ext}", V, F)
        V2, F2 = io.read_mesh(tmp_path / f"m{ext}")
        assert len(F2) == 12 and np.ptp(V2, axis=0) == pytest.approx([100, 50, 30])
    data = (tmp_path / "m.stl").read_bytes()
    (tmp_path / "t.stl").write_bytes(data[:200])
    with pytest.raises(InputError, match="truncated"):
        io.read_mesh(tmp_path / "t.stl")
    io.write_mesh(tmp_path / "small.stl", V / 1000, F)
    with pytest.raises(InputError, match="metres"):
        io.read_mesh(tmp_path / "small.stl")
    kind, _ = io.read_reference_input(tmp_path / "m.ply")
    assert kind == "mesh"
    io.write_cloud(tmp_path / "c.ply", V)
    kind, _ = io.read_reference_input(tmp_path / "c.ply")
    assert kind == "cloud"


def test_points_csv(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text("id,x,y,z,nx,ny,nz,path\nw1,1,2,3,0,0,1,seam\nw2,4,5,6,0,1,0,\n")
    sp = io.read_points(p)
    assert sp.ids == ("w1", "w2") and sp.paths == ("seam", "")
    np.testing.assert_allclose(sp.normals[1], [0, 1, 0])
    io.write_points(tmp_path / "q.csv", sp)
    sq = io.read_points(tmp_path / "q.csv")
    assert sq.ids == sp.ids and np.allclose(sq.xyz, sp.xyz)

    cases = {
        "id,x,y\na,1,2\n": "missing column",
        "id,x,y,z\na,1,2,3\na,4,5,6\n": "duplicate",
        "id,x,y,z\n": "no support points",
        "id,x,y,z\na,1,b,3\n": "not numbers",
        "id,x,y,z\na,nan,1,1\n": "NaN",
        "id,x,y,z\na,1,2\n": "fields",
    }
    for i, (text, msg) in enumerate(cases.items()):
        f = tmp_path / f"bad{i}.csv"
        f.write_text(text)
        with pytest.raises(InputError, match=msg) as e:
            io.read_points(f)
        assert f.name in str(e.value)


def test_calibration(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [10, 20, 30]
    io.write_calibration(tmp_path / "c.json", io.Calibration(object_to_camera=T))
    io.write_calibration(tmp_path / "d.json", io.Calibration(camera_to_robot=T),
                         merge_into=tmp_path / "c.json")
    c = io.read_calibration(tmp_path / "d.json")
    assert np.allclose(c.object_to_camera, T) and np.allclose(c.camera_to_robot, T)
    bad = T.copy()
    bad[0, 1] = 0.5
    (tmp_path / "b.json").write_text(json.dumps({"units": "mm", "camera_to_robot": bad.tolist()}))
    with pytest.raises(InputError, match="not a rigid"):
        io.read_calibration(tmp_path / "b.json")
    (tmp_path / "m.json").write_text(json.dumps({"units": "m", "camera_to_robot": T.tolist()}))
    with pytest.raises(InputError, match="units"):
        io.read_calibration(tmp_path / "m.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(InputError, match="JSON"):
        io.read_calibration(tmp_path / "x.json")


def test_views(tmp_path, box_points):
    io.write_views(tmp_path / "v", [(0.0, io.Cloud(box_points)), (45.0, io.Cloud(box_points + 1))])
    vs = io.read_views(tmp_path / "v")
    assert vs.angles_deg == (0.0, 45.0) and len(vs) == 2
    assert [a for a, _ in vs] == [0.0, 45.0]
    d = json.loads((tmp_path / "v/views.json").read_text())
    d["angles_deg"].append(90.0)
    (tmp_path / "v/views.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="2 entries|3 entries"):
        io.read_views(tmp_path / "v")
    d["angles_deg"] = [0.0, 45.0]
    d["files"][1] = "missing.ply"
    (tmp_path / "v/views.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match="missing"):
        io.read_views(tmp_path / "v")
    with pytest.raises(InputError, match="views.json"):
        io.read_views(tmp_path)


def test_captures(tmp_path, rng):
    xyz = rng.uniform(-200, 200, size=(20, 30, 3))
    xyz[0, 0] = np.nan
    rgb = rng.integers(0, 255, size=(20, 30, 3), dtype=np.uint8)
    board = io.Board((9, 6), 20.0, 2.0)
    io.write_captures(tmp_path / "c", board, [(xyz, rgb)] * 3, angles_deg=[0, 30, 60])
    cs = io.read_captures(tmp_path / "c")
    assert cs.angles_deg == (0.0, 30.0, 60.0) and cs.board == board
    x2, r2 = cs.load(0)
    assert np.isnan(x2[0, 0, 0]) and np.allclose(x2[1:], xyz[1:], atol=1e-3) and (r2 == rgb).all()
    assert board.object_points().shape == (54, 3)
    poses = [np.eye(4)] * 2
    io.write_captures(tmp_path / "h", board, [(xyz, rgb)] * 3, flange_to_robot=poses)
    with pytest.raises(InputError, match="flange_to_robot"):
        io.read_captures(tmp_path / "h")
    (tmp_path / "bad.npz").write_bytes(b"PK garbage")
    with pytest.raises(InputError, match="bad.npz"):
        io.read_capture(tmp_path / "bad.npz")
    np.savez(tmp_path / "k.npz", xyz=xyz)
    with pytest.raises(InputError, match="rgb"):
        io.read_capture(tmp_path / "k.npz")


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(RuntimeError):
        with io.atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert not target.exists() and not list(tmp_path.iterdir())


def test_matrix_txt(tmp_path):
    (tmp_path / "a.txt").write_text("1 2 3\n4\t5\t6\n")
    assert io.read_matrix_txt(tmp_path / "a.txt").shape == (2, 3)
    (tmp_path / "b.txt").write_text("1 2 x\n")
    with pytest.raises(InputError, match="b.txt"):
        io.read_matrix_txt(tmp_path / "b.txt")
