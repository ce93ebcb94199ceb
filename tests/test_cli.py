"""The command line through the contract: exit codes, one-line errors, no half-written outputs."""
import json
import subprocess
import sys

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
