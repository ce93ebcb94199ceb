"""The command line through the contract: exit codes, one-line errors, no half-written outputs."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from batloc.cli import main

FAST_TOML = """
[reference]
spacing_mm = 3.0
"""


@pytest.fixture(scope="module")
def case_dir(tmp_path_factory):
    from batloc.sim import small_case, write_case

    d = tmp_path_factory.mktemp("case")
    write_case(small_case(seed=2, kind="pouch", stride=6), d)
    (d / "fast.toml").write_text(FAST_TOML)
    return d


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _loc_args(d, out, **over):
    args = {"--reference": d / "reference.stl", "--points": d / "points.csv", "--scan": d / "scan.ply",
            "--calibration": d / "calibration.json", "--config": d / "fast.toml", "--out": out,
            "--cache": d / "cache"}
    args.update(over)
    flat = ["localize", "--quiet"]
    for k, v in args.items():
        if v is not None:
            flat += [k, v]
    return flat


def test_version_and_usage(capsys):
    code, out, _ = _run(capsys, "--version")
    assert code == 0 and out.startswith("batloc ")
    code, _, err = _run(capsys, "localize", "--points", "p.csv")
    assert code == 2


def test_console_script_no_traceback(tmp_path):
    exe = [sys.executable, "-m", "batloc", "localize", "--reference", str(tmp_path / "nope.stl"),
           "--points", str(tmp_path / "p.csv"), "--scan", str(tmp_path / "s.ply"), "--out", str(tmp_path / "r.json")]
    p = subprocess.run(exe, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = [l for l in p.stderr.strip().splitlines() if l.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr
    assert not (tmp_path / "r.json").exists()


def _bad(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("what", ["dup_ids", "missing_col", "empty_scan", "text_scan", "nonrigid_calib",
                                  "points_off", "preset_and_config", "bad_toml", "unknown_key",
                                  "missing_view", "views_no_o2c", "huge_scan", "up_zero", "up_text",
                                  "fixture_no_o2c", "fixture_garbage"])
def test_bad_inputs_exit_2(case_dir, tmp_path, capsys, what):
    out = tmp_path / "r.json"
    over = {}
    if what == "dup_ids":
        over["--points"] = _bad(tmp_path, "p.csv", "id,x,y,z\na,0,0,0\na,1,1,1\n")
    elif what == "missing_col":
        over["--points"] = _bad(tmp_path, "p.csv", "id,x,y\na,0,0\n")
    elif what == "empty_scan":
        over["--scan"] = _bad(tmp_path, "s.ply", "")
    elif what == "text_scan":
        over["--scan"] = _bad(tmp_path, "s.ply", "these are not points\n")
    elif what == "nonrigid_calib":
        T = np.eye(4)
        T[0, 0] = 1.3
        over["--calibration"] = _bad(tmp_path, "c.json", json.dumps({"units": "mm", "object_to_camera": T.tolist()}))
    elif what == "points_off":
        over["--points"] = _bad(tmp_path, "p.csv", "id,x,y,z\nfar,0,0,900\n")
    elif what == "preset_and_config":
        over["--preset"] = "A"
    elif what == "bad_toml":
        over["--config"] = _bad(tmp_path, "c.toml", "[fine\n")
    elif what == "unknown_key":
        over["--config"] = _bad(tmp_path, "c.toml", "[fine]\nno_such_parameter = 3\n")
    elif what == "missing_view":
        import shutil

        v = tmp_path / "views"
        shutil.copytree(case_dir / "views", v)
        (v / "view_03.ply").unlink()
        over.update({"--scan": None, "--views": v})
    elif what == "huge_scan":  # refused from the header, before reading 60M points
        over["--scan"] = _bad(tmp_path, "s.ply", "ply\nformat binary_little_endian 1.0\n"
                              "element vertex 60000000\nproperty float x\nproperty float y\n"
                              "property float z\nend_header\n")
    elif what == "up_zero":
        over["--reference-up"] = "0,0,0"
    elif what == "up_text":
        over["--reference-up"] = "up"
    elif what == "fixture_no_o2c":
        over.update({"--fixture": case_dir / "fixture.stl",
                     "--calibration": _bad(tmp_path, "c.json", json.dumps({"units": "mm",
                                                                         "camera_to_robot": np.eye(4).tolist()}))})
    elif what == "fixture_garbage":
        over["--fixture"] = _bad(tmp_path, "f.stl", "solid nothing here\n")
    elif what == "views_no_o2c":
        over.update({"--scan": None, "--views": case_dir / "views",
                     "--calibration": _bad(tmp_path, "c.json", json.dumps({"units": "mm",
                                                                         "camera_to_robot": np.eye(4).tolist()}))})
    code, _, err = _run(capsys, *_loc_args(case_dir, out, **over))
    assert code == 2, err
    msg = [l for l in err.strip().splitlines() if l.strip()]
    assert len(msg) == 1 and msg[0].startswith("batloc: error:"), err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".r.")]


@pytest.mark.slow
def test_localize_scan_writes_contract_json(case_dir, tmp_path, capsys):
    out, csv = tmp_path / "r.json", tmp_path / "r.csv"
    code, _, err = _run(capsys, *_loc_args(case_dir, out), "--csv", csv, "--table-angle", "90")
    d = json.loads(out.read_text())
    assert code == {"ok": 0, "partial": 4, "rejected": 3}[d["status"]], err
    assert d["schema"] == "batloc.localization/2"
    assert d["placement"]["source"] == "found" and len(d["placement"]["reference_up"]) == 3
    assert set(d["timings_s"]) >= {"preprocessing", "merging", "coarse_registration", "fine_registration", "total"}
    assert np.asarray(d["reference_to_camera"]).shape == (4, 4)
    assert d["parameters"]["reference"]["spacing_mm"] == 3.0  # the effective configuration
    ids = [l.split(",")[0] for l in (case_dir / "points.csv").read_text().splitlines()[1:]]
    assert [p["id"] for p in d["points"]] == ids
    for p in d["points"]:
        assert p["sigma_mm"] >= 0 and p["status"] in ("ok", "uncertain", "unseen")
        assert (p["status"] == "ok") == (not p["reasons"])
        if d["status"] in ("ok", "partial"):
            assert {"camera", "object", "robot", "normal_camera", "normal_object", "normal_robot"} <= set(p)
            assert abs(np.linalg.norm(p["normal_robot"]) - 1.0) < 1e-6
        else:
            assert not {"camera", "object", "robot"} & set(p)
    assert csv.read_text().splitlines()[0].startswith("id,")


def test_localize_with_up_and_fixture_exit_codes(case_dir, tmp_path, capsys):
    """``--reference-up`` and ``--fixture`` as an integrator gives them; the exit code follows the
    status (0 ok, 4 partial) and the JSON says the placement was given."""
    out, csv = tmp_path / "r.json", tmp_path / "r.csv"
    code, _, err = _run(capsys, *_loc_args(case_dir, out, **{"--scan": None, "--views": case_dir / "views"}),
                        "--reference-up", "0,0,1", "--fixture", case_dir / "fixture.stl", "--csv", csv)
    d = json.loads(out.read_text())
    assert d["status"] in ("ok", "partial"), d["reasons"]
    assert code == {"ok": 0, "partial": 4}[d["status"]], err
    assert d["placement"]["source"] == "given" and d["placement"]["reference_up"][2] > 0.99
    head = csv.read_text().splitlines()[0].split(",")
    assert head[-2:] == ["sigma_mm", "status"] and "normal_robot_x" in head
    # one point the table hides (the module's bottom face centre): partial, exit 4, that point unseen
    lines = (case_dir / "points.csv").read_text().splitlines()
    assert lines[0] == "id,x,y,z,nx,ny,nz,path"
    pts = "\n".join(lines + ["under_the_module,0,0,0,0,0,-1,"]) + "\n"
    (tmp_path / "p.csv").write_text(pts)
    code, _, err = _run(capsys, *_loc_args(case_dir, out, **{"--scan": None, "--views": case_dir / "views",
                                                             "--points": tmp_path / "p.csv"}),
                        "--reference-up", "0,0,1")
    d = json.loads(out.read_text())
    assert code == 4 and d["status"] == "partial", err
    under = [p for p in d["points"] if p["id"] == "under_the_module"][0]
    assert under["status"] == "unseen" and under["reasons"] and "robot" in under


# --------------------------------------------------------------- inputs that cannot hurt (issue 13)
def _calib_without_c2r(case_dir, tmp_path, scale=1.0):
    d = json.loads((case_dir / "calibration.json").read_text())
    T = np.asarray(d["object_to_camera"], dtype=float)
    T[:3, 3] *= scale
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"units": "mm", "object_to_camera": T.tolist()}))
    return p


@pytest.mark.parametrize("what", ["calib_metres", "points_metres"])
def test_metres_inputs_exit_2(case_dir, tmp_path, capsys, what):
    out = tmp_path / "r.json"
    if what == "calib_metres":
        over = {"--calibration": _calib_without_c2r(case_dir, tmp_path, 1e-3)}
    else:
        lines = (case_dir / "points.csv").read_text().splitlines()
        rows = [l.split(",") for l in lines[1:]]
        text = lines[0] + "\n" + "\n".join(",".join([r[0]] + [f"{float(v) / 1000:.6f}" for v in r[1:4]] + r[4:])
                                           for r in rows) + "\n"
        over = {"--points": _bad(tmp_path, "p.csv", text)}
    code, _, err = _run(capsys, *_loc_args(case_dir, out, **over))
    msg = [l for l in err.strip().splitlines() if l.strip()]
    assert code == 2 and len(msg) == 1 and "looks like metres" in msg[0], err
    assert str(over.popitem()[1]) in msg[0] and not out.exists()


STAGES = ("preprocessing", "merging", "coarse_registration", "fine_registration")


@pytest.fixture(scope="module")
def loc_result(case_dir):
    """The small case localized once through the library (views, fixture, up given: ok or partial);
    the CLI tests below replay it."""
    from batloc.cli._runner import load_inputs
    from batloc.config import load_config
    from batloc.pipeline import localize

    cfg = load_config(case_dir / "fast.toml", None)
    placement = cfg.reference.placement.model_copy(update={"reference_up": (0.0, 0.0, 1.0)})
    cfg = cfg.model_copy(update={"reference": cfg.reference.model_copy(update={"placement": placement})})
    ref, sp, _, views, calib, fix = load_inputs(case_dir / "reference.stl", case_dir / "points.csv", None,
                                                case_dir / "views", case_dir / "calibration.json", cfg,
                                                case_dir / "cache", case_dir / "fixture.stl")
    result = localize(ref, sp, views=views, calibration=calib, fixture=fix, config=cfg)
    assert result.status in ("ok", "partial"), result.reasons
    return result


@pytest.fixture()
def replay(monkeypatch, loc_result):
    """``batloc.pipeline.localize`` replaced by the cached result (its stages still reported)."""
    import batloc.pipeline

    def fake(ref, sp, on_stage=None, **kw):
        for s in STAGES:
            on_stage(s)
        return loc_result

    monkeypatch.setattr(batloc.pipeline, "localize", fake)
    return loc_result


def _new_files(tmp_path, before):
    return sorted(p.name for p in tmp_path.iterdir() if p.name not in before)


@pytest.mark.parametrize("where", ["localize", "report"])
def test_ctrl_c_leaves_nothing_new(case_dir, tmp_path, capsys, monkeypatch, replay, where):
    import batloc.pipeline
    import batloc.report

    out, csv, rep = tmp_path / "r.json", tmp_path / "r.csv", tmp_path / "report"
    out.write_text("previous result\n")
    rep.mkdir()
    (rep / "index.html").write_text("previous report")
    before = {p.name for p in tmp_path.iterdir()}

    def interrupted(*a, **k):
        if where == "report":  # half-way through the report: its folder has a file already
            folder = Path(a[0])
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "overview.png").write_bytes(b"x")
        raise KeyboardInterrupt

    monkeypatch.setattr(batloc.pipeline if where == "localize" else batloc.report,
                        "localize" if where == "localize" else "write_report", interrupted)
    code, _, err = _run(capsys, *_loc_args(case_dir, out), "--csv", csv, "--report", rep)
    assert code == 130 and err.strip().splitlines()[-1] == "batloc: interrupted; nothing written", err
    assert _new_files(tmp_path, before) == []  # no CSV, no lock, no staging folder
    assert out.read_text() == "previous result\n"
    assert sorted(p.name for p in rep.iterdir()) == ["index.html"]


def test_outputs_replace_previous_as_one_unit(case_dir, tmp_path, capsys, replay):
    out, csv, rep = tmp_path / "r.json", tmp_path / "r.csv", tmp_path / "report"
    rep.mkdir()
    (rep / "stale.txt").write_text("from an older run")
    code, _, err = _run(capsys, *_loc_args(case_dir, out), "--csv", csv, "--report", rep)
    assert code == replay.exit_code, err
    assert json.loads(out.read_text())["status"] == replay.status and csv.exists()
    assert (rep / "index.html").exists() and not (rep / "stale.txt").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.csv", "r.json", "report"]


def test_second_run_on_same_out_refused(case_dir, tmp_path, capsys, replay):
    out = tmp_path / "r.json"
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time\nfrom batloc.io import output_lock\n"
                               f"with output_lock({str(out)!r}):\n    print('held', flush=True)\n"
                               "    sys.stdin.read()\n"],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        code, _, err = _run(capsys, *_loc_args(case_dir, out))
        msg = [l for l in err.strip().splitlines() if l.strip()]
        assert code == 2 and len(msg) == 1 and f"another batloc run is writing {out}" in msg[0], err
        assert not out.exists()
    finally:
        holder.communicate("", timeout=30)
    assert holder.returncode == 0 and not (tmp_path / "r.json.lock").exists()
    code, _, err = _run(capsys, *_loc_args(case_dir, out))  # the lock released: the run goes ahead
    assert code == replay.exit_code and out.exists(), err


def test_compile_notice_and_plain_stage_lines(case_dir, tmp_path, capsys, monkeypatch, replay):
    import time

    import batloc.cli._runner as runner
    import batloc.pipeline

    monkeypatch.setattr(runner, "COMPILE_NOTICE_AFTER_S", 0.05)
    monkeypatch.setattr(batloc.pipeline, "warm_up", lambda: time.sleep(0.5) or 0.5)
    args = [a for a in _loc_args(case_dir, tmp_path / "r.json") if a != "--quiet"]
    code, _, err = _run(capsys, *args)
    lines = err.strip().splitlines()
    assert code == replay.exit_code, err
    assert "batloc: compiling kernels (once per install, about 15 s)..." in lines
    assert lines.index("batloc: compiling kernels (once per install, about 15 s)...") < lines.index(
        "batloc: coarse registration (FPFH + TEASER++)")
    assert "batloc: fine registration (BCPD++)" in lines and "_runner.py" not in err and "[dim]" not in err
    monkeypatch.setattr(batloc.pipeline, "warm_up", lambda: 0.0)  # warm: no notice
    _, _, err = _run(capsys, *args)
    assert "compiling" not in err
    _, _, err = _run(capsys, *args, "--quiet")
    assert err == ""


@pytest.mark.slow
def test_progress_without_terminal_and_no_robot_warning(case_dir, tmp_path):
    """A real run, stderr a pipe: plain stage lines, no markup or source locations, and one warning
    line for a calibration without camera_to_robot (the result has no robot coordinates)."""
    out = tmp_path / "r.json"
    over = {"--calibration": _calib_without_c2r(case_dir, tmp_path), "--scan": None, "--views": case_dir / "views",
            "--fixture": case_dir / "fixture.stl", "--reference-up": "0,0,1"}
    args = [str(a) for a in _loc_args(case_dir, out, **over) if a != "--quiet"]
    p = subprocess.run([sys.executable, "-m", "batloc", *args], capture_output=True, text=True, timeout=600)
    lines = p.stderr.strip().splitlines()
    assert p.returncode in (0, 4), p.stderr
    assert [l for l in lines if "no camera_to_robot: no robot coordinates" in l] == [
        "batloc: warning: no camera_to_robot: no robot coordinates (camera and object frames only)"]
    for stage in ("coarse registration (FPFH + TEASER++)", "fine registration (BCPD++)",
                  "writing outputs"):
        assert f"batloc: {stage}" in lines, p.stderr
    assert "_runner.py" not in p.stderr and "\x1b[" not in p.stderr and "[dim]" not in p.stderr
    pts = json.loads(out.read_text())["points"]
    assert all("camera" in pt and "robot" not in pt for pt in pts if pt["status"] == "ok")


@pytest.fixture(scope="module")
def twin(case_dir):
    """The case behind ``case_dir`` (the simulator is deterministic) for its true deformation."""
    from batloc.sim import small_case

    return small_case(seed=2, kind="pouch", stride=6)


@pytest.mark.parametrize("frame", ["robot", "camera"])
def test_deformed_mesh_lies_on_the_twins_deformed_module(case_dir, tmp_path, capsys, replay, twin, frame):
    """``--deformed-mesh``: the reference mesh's vertices, row for row, carried onto the deformed
    module, within 2 mm median of the twin's true deformed vertices (and much closer than the
    rigidly placed mesh); camera frame without camera_to_robot."""
    from batloc import io
    from batloc.transforms import apply

    calib = case_dir / "calibration.json"
    if frame == "camera":
        calib = tmp_path / "no_robot.json"
        calib.write_text(json.dumps({"units": "mm", "object_to_camera": twin.object_to_camera.tolist()}))
    out, mesh = tmp_path / "r.json", tmp_path / "deformed.ply"
    code, so, err = _run(capsys, *_loc_args(case_dir, out, **{"--calibration": calib}), "--deformed-mesh", mesh)
    assert code == replay.exit_code, err
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix != ".json" or p == out) == ["deformed.ply", "r.json"]
    V_ref, F_ref = io.read_mesh(case_dir / "reference.stl")
    V, F = io.read_mesh(mesh)
    assert V.shape == V_ref.shape and np.array_equal(F, F_ref)
    T = twin.reference_to_camera if frame == "camera" else twin.camera_to_robot @ twin.reference_to_camera
    true = apply(T, twin.deform(V_ref))
    err_mm = np.linalg.norm(V - true, axis=1)
    rigid_mm = np.linalg.norm(apply(T, V_ref) - true, axis=1)
    assert np.median(err_mm) < 2.0, (np.median(err_mm), np.percentile(err_mm, 95))  # 0.93 mm when written
    assert np.median(err_mm) < 0.5 * np.median(rigid_mm), (np.median(err_mm), np.median(rigid_mm))


def test_deformed_mesh_refused_for_a_cloud_reference(case_dir, tmp_path, capsys, replay):
    from batloc import io

    V, _ = io.read_mesh(case_dir / "reference.stl")
    cloud_ref = tmp_path / "ref_cloud.ply"
    io.write_cloud(cloud_ref, V)
    out = tmp_path / "r.json"
    for over, extra, word in (({"--reference": cloud_ref}, tmp_path / "d.ply", "point cloud"),
                              ({}, tmp_path / "d.xyz", "writes a mesh")):
        code, _, err = _run(capsys, *_loc_args(case_dir, out, **over), "--deformed-mesh", extra)
        msg = [l for l in err.strip().splitlines() if l.strip()]
        assert code == 2 and len(msg) == 1 and word in msg[0], err
        assert not out.exists() and not extra.exists()


def test_rejected_result_leaves_an_empty_deformed_mesh(case_dir, tmp_path, capsys, monkeypatch, loc_result):
    """A rejected result gives the robot no coordinates: the mesh is written empty (no earlier
    run's mesh left in its place), like --poses gets its header only."""
    import dataclasses

    import batloc.pipeline

    rejected = dataclasses.replace(loc_result, status="rejected", reasons=("a gate tripped (test)",),
                                   points=loc_result.points.withheld())
    monkeypatch.setattr(batloc.pipeline, "localize", lambda *a, on_stage=None, **k: rejected)
    out, mesh = tmp_path / "r.json", tmp_path / "deformed.ply"
    mesh.write_text("an earlier run's mesh")
    code, _, err = _run(capsys, *_loc_args(case_dir, out), "--deformed-mesh", mesh)
    assert code == 3, err
    head = mesh.read_text()
    assert head.startswith("ply\n") and "element vertex 0\n" in head and "element face 0\n" in head
