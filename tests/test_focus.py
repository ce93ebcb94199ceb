"""``--only`` (batloc.focus): the selection, its region, and the fine stage on that region alone."""
from __future__ import annotations

import numpy as np
import pytest

from batloc.cli import main
from batloc.errors import InputError
from batloc.focus import focus_region, focused_config, near, parse_selection, select_points
from batloc.types import Cloud, SupportPoints


def _points():
    ids = ("a", "b", "p1", "p2", "p3", "q1", "q2", "seam")
    xyz = np.arange(24, dtype=float).reshape(8, 3)
    paths = ("", "", "seam", "seam", "seam", "q", "q", "q2")
    return SupportPoints(ids, xyz, None, paths)


def test_parse_selection_splits_strips_and_dedups():
    assert parse_selection(" a, path:seam ,,a,id:path:x ") == ("a", "path:seam", "id:path:x")
    assert parse_selection(None) is None
    for bad in ("", " , ", "path:", "a,id:"):
        with pytest.raises(InputError):
            parse_selection(bad)


def test_select_ids_and_paths_in_file_order():
    sp, sel = select_points(_points(), ("path:seam", "b"))
    assert sp.ids == ("b", "p1", "p2", "p3")
    assert sp.paths == ("", "seam", "seam", "seam")  # the whole path: followed
    np.testing.assert_array_equal(sp.xyz, _points().xyz[[1, 2, 3, 4]])
    assert sel.paths == ("seam",)


def test_a_point_alone_out_of_a_path_is_reported_alone():
    sp, sel = select_points(_points(), ("p2", "q1", "q2"))
    assert sp.ids == ("p2", "q1", "q2")
    assert sp.paths == ("", "q", "q")  # seam is not whole: p2 is a point; q is (all its ids are given)
    assert sel.paths == ("q",)


def test_a_name_both_id_and_path_is_unambiguous():
    # "seam" is an id and a path name: bare (or id:) is the id, path: the path
    assert select_points(_points(), ("seam",))[0].ids == ("seam",)
    assert select_points(_points(), ("id:seam",))[0].ids == ("seam",)
    assert select_points(_points(), ("path:seam",))[0].ids == ("p1", "p2", "p3")


def test_unknown_names_one_line_naming_the_file_and_the_names():
    with pytest.raises(InputError) as e:
        select_points(_points(), ("a", "nope", "path:nothing", "q"), "pts.csv")
    msg = str(e.value)
    assert "pts.csv" in msg and "nope" in msg and "path:nothing" in msg and "\n" not in msg
    assert "write path:q" in msg  # a bare path name gets the hint
    assert "'a'" not in msg and ", a," not in msg


def test_near_points_and_segments():
    anchors = np.array([[0.0, 0, 0], [100.0, 0, 0], [0.0, 300, 0]])
    X = np.array([[50.0, 9.9, 0], [50.0, 10.1, 0], [-10.0, 0, 0], [-10.1, 0, 0], [0, 150, 0], [0, 290, 0]])
    # path only between the first two anchors: the segment counts, the third anchor alone
    got = near(X, anchors, ("s", "s", ""), 10.0)
    np.testing.assert_array_equal(got, [True, False, True, False, False, True])
    # no paths: points only
    np.testing.assert_array_equal(near(X, anchors, None, 10.0), [False, False, True, False, False, True])


def test_region_and_its_fine_config():
    from batloc.config import get_preset

    rng = np.random.default_rng(0)
    model = rng.uniform(-200, 200, (20000, 3))
    scan = Cloud(model + rng.normal(0, 0.2, model.shape))
    reg = focus_region(model, scan, np.array([[150.0, 150, 150]]), None, 60.0)
    d = np.linalg.norm(model - 150.0, axis=1)
    np.testing.assert_array_equal(reg.model, d <= 60.0)
    assert 0.0 < reg.model_fraction < 0.05 and reg.scale_ratio > 3
    cfg = get_preset("B")
    fc = focused_config(cfg, reg)
    assert fc.fine.n_points == max(cfg.focus.min_region_points, round(cfg.fine.n_points * reg.model_fraction))
    # the kernel is as wide in mm as in the full run: normalised lengths scale with the spread
    assert fc.fine.bcpd.beta == pytest.approx(cfg.fine.bcpd.beta * reg.scale_ratio)
    assert fc.fine.bcpd.tol == pytest.approx(cfg.fine.bcpd.tol * reg.scale_ratio)
    assert fc.fine.bcpd.lmbd == cfg.fine.bcpd.lmbd
    assert fc.focus == cfg.focus and fc.coarse == cfg.coarse
    with pytest.raises(InputError):
        focus_region(model, scan, np.array([[1e4, 0, 0]]), None, 10.0)


def test_cli_unknown_only_names_exit_2_one_line(tmp_path, capsys):
    from batloc.sim import small_case, write_case

    d = write_case(small_case(seed=3, kind="pouch", stride=8), tmp_path / "case")
    out = tmp_path / "r.json"
    code = main(["localize", "--quiet", "--reference", str(d / "reference.stl"), "--points", str(d / "points.csv"),
                 "--scan", str(d / "scan.ply"), "--calibration", str(d / "calibration.json"), "--out", str(out),
                 "--cache", str(tmp_path / "cache"), "--only", "no_such_weld,path:no_such_path"])
    err = capsys.readouterr().err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, err
    assert "points.csv" in lines[0] and "no_such_weld" in lines[0] and "path:no_such_path" in lines[0]
    assert not out.exists()


@pytest.fixture(scope="module")
def twin_runs(tmp_path_factory):
    """A small twin case localized in full and with ``focus.only`` (4 points at one end of the stack)."""
    from batloc.config import get_preset, with_reference_up
    from batloc.pipeline import localize
    from batloc.reference import build_reference
    from batloc.sim import small_case

    case = small_case(seed=5, kind="pouch", stride=6, connector=True)  # ends that differ: accepted
    R = np.asarray(case.reference_to_object)[:3, :3]
    cfg = with_reference_up(get_preset("B"), tuple(R.T @ np.array([0.0, 0.0, 1.0])))
    ref = build_reference(case.reference_mesh, cfg.reference, cache_dir=tmp_path_factory.mktemp("cache"))
    s = case.points.xyz @ ref.stack_axis
    only = tuple(case.points.ids[i] for i in np.argsort(s)[:4])
    kw = dict(views=case.views, calibration=case.calibration, fixture=case.fixture_mesh)
    full = localize(ref, case.points, config=cfg, **kw)
    focus = localize(ref, case.points, config=cfg.model_copy(update={"focus": cfg.focus.model_copy(
        update={"only": only})}), **kw)
    return case, only, full, focus


@pytest.mark.slow
def test_only_agrees_with_the_full_run_on_a_smaller_model(twin_runs):
    case, only, full, focus = twin_runs
    assert full.status != "rejected" and focus.status != "rejected"
    assert focus.points.ids == tuple(i for i in case.points.ids if i in only)
    f = focus.quality["focus"]
    assert f["model_points"] < 0.25 * f["model_points_whole"] and f["scan_points"] < 0.25 * f["scan_points_whole"]
    assert len(focus.extras["model_deformed"]) < 0.5 * len(full.extras["model_deformed"])  # BCPD's own model
    rows = [full.points.ids.index(i) for i in focus.points.ids]
    d = np.linalg.norm(focus.points.robot - full.points.robot[rows], axis=1)
    # each run's estimate is ~0.5 mm from truth here (the twin's median, bench/results/variants.md);
    # two such estimates with independent errors differ by up to ~2x that: 1.0 mm (0.78 mm on an AMD
    # EPYC, below 0.75 mm on the Intel Xeon the limit was first set on: another CPU's floating point
    # moves them). A focus that lost the along-stack walk was 20-30 mm off (docs/engagement.md)
    assert d.max() < 1.0, d
    truth = {pid: i for i, pid in enumerate(case.points.ids)}
    err = np.linalg.norm(focus.points.robot - case.truth.robot[[truth[i] for i in focus.points.ids]], axis=1)
    assert err.max() < 1.0, err
    # the module-level verdict on the rigid pose is the same: same coarse result and placement
    np.testing.assert_allclose(focus.reference_to_camera, full.reference_to_camera)
    assert focus.parameters["focus"]["only"] == list(only)


def test_a_placement_decided_on_the_deformed_models_keeps_the_whole_module():
    """The check between resting orientations fits the deformation under each: --only must not
    change it, so the fine stage keeps the whole module there."""
    from types import SimpleNamespace

    from batloc.config import get_preset
    from batloc.focus import focus_fine_stage
    from batloc.registration.coarse import CoarseConfig, CoarseResult, Rival

    cfg = get_preset("B")
    rival = Rival(np.eye(4), 1, "p1:teaser", 0.05)
    assert rival.placement != 0 and rival.margin < CoarseConfig().deformed_check_below

    class Coarse(SimpleNamespace):
        decided_on_deformed = CoarseResult.decided_on_deformed
        deformed_check_rivals = CoarseResult.deformed_check_rivals
        needs_deformed_decision = CoarseResult.needs_deformed_decision

    class Pose:
        def fit(self, scan, config, tree):
            return ("whole module's deform stage", scan, config, tree)

    coarse = Coarse(flip_margin=0.05, rivals=(rival,), placement=0, reference_to_camera=np.eye(4))
    pose, scan, tree = Pose(), Cloud(np.zeros((5, 3))), object()
    out = focus_fine_stage(pose, scan, tree, _points(), coarse, cfg)
    assert out[0] is pose and out[1] is scan and out[2] is tree
    assert out[3](pose, scan, tree) == ("whole module's deform stage", scan, cfg, tree)
    assert "whole module" in out[4]["region"]


@pytest.mark.slow
def test_cli_only_writes_the_selected_points_and_records_the_selection(tmp_path, capsys):
    import json

    from batloc.sim import small_case, write_case

    case = small_case(seed=3, kind="pouch", stride=8, connector=True)
    d = write_case(case, tmp_path / "case")
    path = next(p for p in case.points.paths if p)
    lone = next(i for i, p in zip(case.points.ids, case.points.paths) if p != path)
    (tmp_path / "fast.toml").write_text("[reference]\nspacing_mm = 3.0\n")
    out = tmp_path / "r.json"
    code = main(["localize", "--quiet", "--reference", str(d / "reference.stl"), "--points", str(d / "points.csv"),
                 "--views", str(d / "views"), "--calibration", str(d / "calibration.json"), "--out", str(out),
                 "--cache", str(tmp_path / "cache"), "--config", str(tmp_path / "fast.toml"), "--stages", "rigid",
                 "--only", f"{lone}, path:{path}"])
    assert code in (0, 3, 4), capsys.readouterr().err
    res = json.loads(out.read_text())
    want = [i for i, p in zip(case.points.ids, case.points.paths) if p == path or i == lone]
    assert [p["id"] for p in res["points"]] == want
    assert res["parameters"]["focus"]["only"] == [lone, f"path:{path}"]
