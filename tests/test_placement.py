"""The real cell: CAD in any frame, resting orientations, the stack axis, fixtures and contact,
a verdict per point (issue 12). Twin cases in a random CAD export frame; errors in mm."""
from __future__ import annotations

import numpy as np
import pytest
from _upright import upright
from scipy.spatial.transform import Rotation
from test_reference import box as _box

from batloc.config import PipelineConfig, with_reference_up
from batloc.pipeline import localize
from batloc.placement import find_stack_axis, mesh_surface_elements, resting_candidates
from batloc.reference import build_reference
from batloc.sim import small_case


def _true_up(case):
    return np.asarray(case.reference_to_object)[:3, :3].T @ np.array([0.0, 0.0, 1.0])


def test_resting_candidates_of_a_turned_box_are_its_face_normals():
    R = Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix()
    V, _ = _box([-60, -40, 0], [60, 40, 150])
    cands = resting_candidates(V @ R.T + [200.0, -50.0, 30.0])
    ups = np.array([c.up for c in cands])
    assert len(cands) == 6
    for axis in np.eye(3):
        for sign in (1, -1):  # every face can be the one it stands on
            assert np.max(ups @ (sign * R @ axis)) > 0.9999
    probs = [c.probability for c in cands]
    assert probs == sorted(probs, reverse=True)
    # standing on a small end (z) is less likely than lying on a large face (y)
    p_end = max(c.probability for c in cands if abs(c.up @ (R @ [0, 0, 1])) > 0.99)
    p_side = max(c.probability for c in cands if abs(c.up @ (R @ [0, 1, 0])) > 0.99)
    assert p_end < p_side


@pytest.mark.parametrize("kind,n_cells", [("pouch", 5), ("prismatic", 4), ("pouch", 13), ("cylindrical", 6),
                                          ("cylindrical", 9)])
def test_stack_axis_found_in_any_frame(kind, n_cells):
    from batloc.placement import find_stack_axes
    from batloc.sim import ModuleSpec
    from batloc.sim._modules import build_module

    spec = {"pouch": ModuleSpec.pouch, "prismatic": ModuleSpec.prismatic,
            "cylindrical": lambda n: ModuleSpec.cylindrical(n, cells_per_row=7, connector=True)}[kind](n_cells)
    g = build_module(spec)
    R = Rotation.random(random_state=n_cells).as_matrix()
    V = g.vertices @ R.T + [120.0, -300.0, 45.0]
    C, N, A = mesh_surface_elements(V, g.triangles)
    ups = np.array([c.up for c in resting_candidates(V)])
    axis, score, scores = find_stack_axis(C, N, ups, weights=A, spacing_mm=0.5)
    found = find_stack_axes(C, N, ups, weights=A, spacing_mm=0.5)
    assert np.allclose(found.axis, axis) and found.score == score
    truth = R @ [0.0, 0.0, 1.0]  # the twin builds every family with its stack (rows) along its z

    def deg(a, b):
        return np.degrees(np.arccos(min(1.0, abs(float(a @ b)))))

    assert deg(axis, truth) < 0.5
    if kind == "cylindrical":
        # cells in a holder repeat along both lattice directions: the stack is the one between
        # the end plates, the columns (x) the lattice's second direction; a connector tilting the
        # principal axes by degrees does not tilt either
        assert found.lattice_axis is not None and deg(found.lattice_axis, R @ [1.0, 0.0, 0.0]) < 0.5
        assert found.lattice_score > 0.5
        return
    assert found.lattice_axis is None  # flat cells: a stack, whatever repeats across it
    assert score > sorted(scores.values())[-2] + 0.03  # and clearly: the runner-up repeats less


@pytest.fixture(scope="module")
def jaws_case():
    """A pouch module gripped at its bottom end plate by two jaws (in contact), CAD in a random frame."""
    return small_case(7, kind="pouch", stride=4, fixture="jaws", export_frame="random")


@pytest.fixture(scope="module")
def jaws_ref(jaws_case):
    return build_reference(jaws_case.reference_mesh, upright(spacing_mm=2.0, up=_true_up(jaws_case)).reference)


def test_random_export_frame_with_up_given(jaws_case, jaws_ref):
    case = jaws_case
    cfg = upright(spacing_mm=2.0, up=_true_up(case))
    res = localize(jaws_ref, case.points, views=case.views, calibration=case.calibration, fixture=case.fixture_mesh,
                   config=cfg)
    assert res.status in ("ok", "partial"), res.reasons
    assert res.placement.source == "given"
    # the stack axis was found from the CAD alone, in its export frame
    stack_true = np.linalg.inv(case.canonical_to_reference)[:3, :3].T @ [0.0, 0.0, 1.0]
    assert abs(res.placement.stack_axis @ stack_true) > 0.9998
    T_true = case.reference_to_camera
    D = np.linalg.inv(T_true) @ res.reference_to_camera
    assert np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))) < 1.0
    ok = res.points.ok
    err = np.linalg.norm(res.points.robot - case.truth.robot, axis=1)
    assert ok.mean() > 0.8 and err[ok].max() < 2.0 and np.median(err[ok]) < 0.8
    # normals of the deformed surface, against the twin's
    cosang = np.einsum("ij,ij->i", res.points.normal_robot, case.truth.normal_robot)
    assert np.median(np.degrees(np.arccos(np.clip(cosang[ok], -1, 1)))) < 3.0


def test_fixture_points_are_removed_and_hidden_points_unseen(jaws_case, jaws_ref):
    case = jaws_case
    cfg = upright(spacing_mm=2.0, up=_true_up(case))
    res = localize(jaws_ref, case.points, views=case.views, calibration=case.calibration, fixture=case.fixture_mesh,
                   config=cfg)
    q = res.quality
    assert q["scan_points_on_fixture"] > 100          # the jaws were in the scan; they are gone
    assert q["model_points_hidden_by_fixture"] > 20  # and the end plate they grip is expected unseen
    hidden = np.array([p["hidden_by_fixture"] for p in q["per_point"]])
    unseen = np.array([s == "unseen" for s in res.points.status])
    # a point the jaws hide from every view is never called ok
    assert not np.any(hidden & res.points.ok)
    for i in np.flatnonzero(hidden & unseen):
        assert "fixture" in res.points.reasons[i][0]


def test_contact_without_fixture_never_gives_a_wrong_ok_point(jaws_case, jaws_ref):
    case = jaws_case
    cfg = upright(spacing_mm=2.0, up=_true_up(case))
    res = localize(jaws_ref, case.points, views=case.views, calibration=case.calibration, config=cfg)
    assert res.status != "rejected", res.reasons
    assert res.quality["contact_regions"] >= 1  # the jaws, found as scan regions touching the module
    err = np.linalg.norm(res.points.robot - case.truth.robot, axis=1)
    assert err[res.points.ok].max() < 2.0


def _rotation_error_deg(res, case) -> float:
    D = np.linalg.inv(case.reference_to_camera) @ res.reference_to_camera
    return float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))


def test_without_the_up_direction_the_placement_is_found():
    """No hint, CAD in a random frame, jaws in contact: the search over resting orientations
    finds how the module stands. Its sense connector on one end plate tells it from itself turned
    over, on the deformed models (the rigid fitness alone chose upside down on such modules)."""
    case = small_case(7, kind="pouch", stride=4, fixture="jaws", export_frame="random", connector=True)
    cfg = upright(spacing_mm=2.0, up=None)
    ref = build_reference(case.reference_mesh, cfg.reference)
    res = localize(ref, case.points, views=case.views, calibration=case.calibration, fixture=case.fixture_mesh,
                   config=cfg)
    assert res.placement.source == "found"
    assert res.status in ("ok", "partial"), res.reasons
    assert _rotation_error_deg(res, case) < 1.0
    assert abs(res.placement.reference_up @ _true_up(case)) > 0.999
    err = np.linalg.norm(res.points.robot - case.truth.robot, axis=1)
    assert res.points.ok.mean() > 0.8 and err[res.points.ok].max() < 2.0


def test_horizontal_stack_without_the_up_direction_is_right_or_refused():
    """A stack lying on its side is nearly the same turned end for end about the vertical (the
    rigid fitness chose the wrong end on this case): never placed the wrong way round."""
    case = small_case(100, kind="pouch", stride=4, orientation="horizontal", fixture="base_block",
                      export_frame="random", connector=True)
    cfg = upright(spacing_mm=2.0, up=None)
    ref = build_reference(case.reference_mesh, cfg.reference)
    res = localize(ref, case.points, views=case.views, calibration=case.calibration, fixture=case.fixture_mesh,
                   config=cfg)
    if res.status == "rejected":
        assert res.points.robot is None and any("--reference-up" in r for r in res.reasons)
    else:
        assert _rotation_error_deg(res, case) < 1.0


def test_a_module_that_looks_the_same_turned_over_is_refused_without_the_up_direction():
    """Without a connector and with an odd number of cells, the twin's pouch module maps onto
    itself turned over (busbars and terminal blocks included): no geometry tells the two poses
    apart, so it is refused with a hint, never placed the wrong way up. Given the up direction it
    is localized."""
    from batloc.sim import ModuleSpec, SimConfig, simulate_case

    case = simulate_case(5, ModuleSpec.pouch(11, connector=False),
                         SimConfig(stride=4, calibration_captures=False, export_frame="random", fixture="jaws"))
    cfg = upright(spacing_mm=2.0, up=None)
    res = localize(build_reference(case.reference_mesh, cfg.reference), case.points, views=case.views,
                   calibration=case.calibration, fixture=case.fixture_mesh, config=cfg)
    assert res.status == "rejected" and res.points.robot is None
    assert any("--reference-up" in r for r in res.reasons)
    hinted = upright(spacing_mm=2.0, up=_true_up(case))
    res = localize(build_reference(case.reference_mesh, hinted.reference), case.points, views=case.views,
                   calibration=case.calibration, fixture=case.fixture_mesh, config=hinted)
    assert res.status in ("ok", "partial"), res.reasons
    err = np.linalg.norm(res.points.robot - case.truth.robot, axis=1)
    assert err[res.points.ok].max() < 2.0


def test_rejected_result_hands_out_no_coordinates(jaws_case, jaws_ref):
    case = jaws_case
    other = small_case(8, kind="prismatic", stride=4)
    res = localize(jaws_ref, case.points, views=other.views, calibration=other.calibration,
                   config=upright(spacing_mm=2.0, up=_true_up(case)))
    assert res.status == "rejected" and res.exit_code == 3
    P = res.points
    assert P.camera is None and P.object is None and P.robot is None and P.normal_robot is None
    d = res.to_dict()
    assert d["schema"] == "batloc.localization/2"
    assert all(not {"camera", "object", "robot", "normal_robot"} & set(p) for p in d["points"])


def test_report_of_a_rejected_result_shows_the_withheld_estimates(jaws_case, jaws_ref, tmp_path):
    from batloc.report import write_report

    case = jaws_case
    other = small_case(8, kind="prismatic", stride=4)
    res = localize(jaws_ref, case.points, views=other.views, calibration=other.calibration,
                   config=upright(spacing_mm=2.0, up=_true_up(case)))
    assert res.status == "rejected"
    page = write_report(tmp_path / "rep", res).read_text()
    assert "withheld: rejected" in page and "robot xyz mm" not in page
    assert (tmp_path / "rep" / "overview.png").stat().st_size > 1000


def test_scanned_reference_stack_axis_found_or_refused_until_given():
    """A reference scanned from a good module (a sparse scan: the grooves between cells barely
    show). Its stack axis is found (the profile's few large faces no longer drown the grooves'
    repetition) and the module localized; where the repetition is judged too weak, the module is
    refused rather than corrected along a wrong axis (that once gave ok points 5.9 mm off); given
    the axis, it is localized."""
    from batloc.io import SupportPoints

    good = small_case(3, kind="pouch", stride=4, thickness_tolerance=0.0, bulge_mm=(0.0, 0.0))
    worn = small_case(3, kind="pouch", stride=4)  # the same module, swollen
    o2c = good.calibration.object_to_camera
    pts = SupportPoints(good.points.ids, good.truth.camera)  # the plan, on the good module's scan
    ref = build_reference(good.scan, object_to_camera=o2c)
    assert ref.source == "given" and abs(ref.candidates[0].up @ o2c[:3, 2]) > 0.999  # up from the calibration
    assert abs(ref.stack_axis @ o2c[:3, 2]) > np.cos(np.radians(3.0))  # a vertical stack: along up
    res = localize(ref, pts, views=worn.views, calibration=worn.calibration)
    assert res.status in ("ok", "partial"), res.reasons
    err = np.linalg.norm(res.points.camera - worn.truth.camera, axis=1)
    assert err[res.points.ok].max() < 2.0 and res.points.ok.mean() > 0.8
    strict = PipelineConfig().model_copy(update={"gates": PipelineConfig().gates.model_copy(
        update={"min_stack_periodicity": ref.stack_periodicity + 0.05})})
    res = localize(ref, pts, views=worn.views, calibration=worn.calibration, config=strict)
    assert res.status == "rejected" and any("stack axis" in r for r in res.reasons)
    cfg = upright(up=o2c[:3, 2])
    rc = cfg.reference.model_copy(update={"placement": cfg.reference.placement.model_copy(
        update={"stack_axis": tuple(o2c[:3, 2])})})
    cfg = cfg.model_copy(update={"reference": rc})
    res = localize(build_reference(good.scan, rc, object_to_camera=o2c), pts, views=worn.views,
                   calibration=worn.calibration, config=cfg)
    assert res.status in ("ok", "partial"), res.reasons
    err = np.linalg.norm(res.points.camera - worn.truth.camera, axis=1)
    assert err[res.points.ok].max() < 2.0 and res.points.ok.mean() > 0.8


def test_only_rivals_turned_end_for_end_on_the_chosen_face_are_decided_on_the_deformed_models():
    from types import SimpleNamespace

    from batloc.registration.coarse import CoarseConfig, CoarseResult, Rival

    def pose_about_z(deg):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("z", deg, degrees=True).as_matrix()
        return T

    end_for_end = Rival(pose_about_z(190.0), 0, "end_for_end", 0.06)
    nearly_same = Rival(pose_about_z(14.0), 0, "near", 0.06)
    upside_down = Rival(pose_about_z(10.0) @ np.diag([1.0, -1.0, -1.0, 1.0]), 1, "upside_down", 0.06)
    coarse = SimpleNamespace(placement=0, reference_to_camera=pose_about_z(10.0))
    decided = CoarseResult.decided_on_deformed
    turned, other, every = (CoarseConfig(deformed_rivals=m) for m in ("turned", "other_orientations", "all"))
    rivals = (end_for_end, nearly_same, upside_down)
    assert [decided(coarse, r, turned) for r in rivals] == [True, False, True]
    assert [decided(coarse, r, other) for r in rivals] == [False, False, True]
    assert all(decided(coarse, r, every) for r in rivals)


@pytest.mark.slow
def test_horizontal_stack_the_fitness_puts_end_for_end_is_decided_on_the_deformed_models():
    # held-out campaign case 4242/125 (then 183 mm off, fitness margin 0.12); the fix was chosen on it
    from batloc.campaign import draw_case, run_case

    rec = run_case(draw_case(4242, 125, cylindrical_fraction=0.0, design_fraction=0.0), up_given=True)
    assert rec["variant"].startswith("prismatic_horizontal")
    assert rec["verdict"] in ("correct", "partial", "rejected")
    assert rec["n_ok"] == 0 or rec["max_ok_error_mm"] < 2.0


def test_a_placement_the_built_model_would_override_is_refused():
    """localize uses a built reference model's stack axis and resting candidates: a different
    stack_axis or reference_up given at localize time would be ignored, so it is refused; the
    same directions (the stack axis either way along its line), or an up the model did not get,
    pass."""
    from batloc.errors import InputError
    from batloc.pipeline import _check_placement_of_model
    from batloc.placement import PlacementConfig
    from batloc.reference import ReferenceConfig, as_reference_model
    from batloc.types import Cloud

    lo, hi = np.array([-60.0, -40.0, 0.0]), np.array([60.0, 40.0, 150.0])  # points on a box's faces
    rng = np.random.default_rng(0)
    i, face, low = np.arange(2000), rng.integers(0, 3, 2000), rng.random(2000) < 0.5
    P = rng.uniform(lo, hi, (2000, 3))
    P[i, face] = np.where(low, lo[face], hi[face])
    N = np.zeros_like(P)
    N[i, face] = np.where(low, -1.0, 1.0)
    given = as_reference_model(Cloud(P, N), ReferenceConfig(placement=PlacementConfig(
        reference_up=(0.0, 0.0, 1.0), stack_axis=(1.0, 0.0, 0.0))))
    found = as_reference_model(Cloud(P, N), ReferenceConfig(placement=PlacementConfig(stack_axis=(1.0, 0.0, 0.0))))
    ok = [PlacementConfig(), PlacementConfig(reference_up=(0.0, 0.0, 2.0), stack_axis=(-1.0, 0.0, 0.0))]
    for placement in ok:
        _check_placement_of_model(given, placement)
    _check_placement_of_model(found, PlacementConfig(reference_up=(0.0, 1.0, 0.0)))  # used at localize time
    with pytest.raises(InputError, match="stack_axis"):
        _check_placement_of_model(given, PlacementConfig(stack_axis=(0.0, 1.0, 0.0)))
    with pytest.raises(InputError, match="reference_up"):
        _check_placement_of_model(given, PlacementConfig(reference_up=(0.0, 0.0, -1.0)))


def test_rivals_fitted_at_once_decide_as_when_fitted_one_after_the_other():
    """The deformed check fits the chosen pose and its close rivals at the same time (#17): the
    results do not depend on it (every fit, telling set and measure as on one thread)."""
    case = small_case(1, kind="prismatic", stride=4, orientation="horizontal")
    cfg = with_reference_up(PipelineConfig(), _true_up(case))
    ref = build_reference(case.reference_mesh, cfg.reference)

    def run(threads):
        c = cfg.model_copy(update={"fine": cfg.fine.model_copy(update={
            "bcpd": cfg.fine.bcpd.model_copy(update={"threads": threads})})})
        return localize(ref, case.points, views=case.views, calibration=case.calibration, config=c)

    together, apart = run(2), run(1)
    assert together.quality["decided_on_deformed"] is not None  # the check ran, on rivals
    assert together.status == apart.status and together.reasons == apart.reasons
    untimed = [{k: v for k, v in r.quality.items() if k != "acquisition"} for r in (together, apart)]
    assert untimed[0] == untimed[1] and len(untimed[0]) > 20
    assert np.array_equal(together.points.sigma_mm, apart.points.sigma_mm, equal_nan=True)
