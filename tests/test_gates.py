"""Every quality gate trips on a real bad case, and passes a good one."""
import dataclasses

import numpy as np
import pytest
from _upright import upright

from batloc.gates import GateConfig, evaluate_gates
from batloc.io import Cloud, SupportPoints
from batloc.pipeline import localize
from batloc.reference import build_reference

CFG = upright(spacing_mm=3.0)


@pytest.fixture(scope="module")
def pouch():
    from batloc.sim import small_case

    return small_case(seed=5, kind="pouch", stride=4, clamp_post_y_fraction=0.45)  # no strap hidden by a post


@pytest.fixture(scope="module")
def pouch_ref(pouch):
    return build_reference(pouch.reference_mesh, CFG.reference)


@pytest.fixture(scope="module")
def good(pouch, pouch_ref):
    return localize(pouch_ref, pouch.points, views=pouch.views, calibration=pouch.calibration, config=CFG)


def _tripped(res):
    return {k for k, v in res.quality["gates"].items() if not v["ok"]}


def test_good_case_passes_every_gate(good):
    assert good.status == "ok", good.reasons
    assert not _tripped(good)


def test_wrong_module_type_rejected(pouch):
    from batloc.sim import small_case

    other = small_case(seed=6, kind="prismatic", stride=4)
    ref = build_reference(other.reference_mesh, CFG.reference)
    pts = SupportPoints(other.points.ids, other.points.xyz)
    res = localize(ref, pts, views=pouch.views, calibration=pouch.calibration, config=CFG)
    assert res.status == "rejected"
    assert _tripped(res) & {"rigid_inliers", "fit_residual_mm", "coverage", "scan_explained", "rigid_rmse_mm",
                            "flip_margin"}
    assert "camera" not in res.to_dict()["points"][0]


def test_partial_scan_rejected(pouch, pouch_ref):
    views = [v for v in pouch.views if v[0] in (0.0, 45.0)]  # one side only
    res = localize(pouch_ref, pouch.points, views=views, calibration=pouch.calibration, config=CFG)
    assert res.status == "rejected"
    assert _tripped(res) & {"coverage", "min_seen_points"}


def test_turntable_only_scan_refused(pouch, pouch_ref):
    from batloc.errors import InputError

    views = [(a, c.subset(~m)) for (a, c), m in zip(pouch.views, pouch.view_is_module)]
    try:
        res = localize(pouch_ref, pouch.points, views=views, calibration=pouch.calibration, config=CFG)
    except InputError as e:  # nothing left after segmentation: refused as bad input
        assert "scan points" in str(e)
    else:
        assert res.status == "rejected"


def test_heavy_noise_rejected(pouch, pouch_ref):
    rng = np.random.default_rng(0)
    P = pouch.scan.points
    noisy = Cloud(P + rng.normal(0, 2.5, P.shape))
    res = localize(pouch_ref, pouch.points, scan=noisy, calibration=pouch.calibration, config=CFG)
    assert res.status == "rejected"
    assert _tripped(res) & {"fit_residual_mm", "scan_explained", "coverage", "rigid_inliers", "rigid_rmse_mm"}


def test_wrong_turntable_calibration_rejected(pouch, pouch_ref):
    from scipy.spatial.transform import Rotation

    from batloc.io import Calibration
    from batloc.transforms import make_transform

    d = make_transform(Rotation.from_rotvec(np.deg2rad([3.0, 0.0, 0.0])).as_matrix(), [0.0, 8.0, 0.0])
    calib = Calibration(pouch.calibration.camera_to_robot, pouch.calibration.object_to_camera @ d)
    res = localize(pouch_ref, pouch.points, views=pouch.views, calibration=calib, config=CFG)
    assert res.status == "rejected", res.quality["gates"]
    # the views themselves say so, whatever the fit: neighbouring views disagree by millimetres
    assert "view_gap_mm" in _tripped(res) and any("recalibrate" in r for r in res.reasons)


def test_the_right_calibration_passes_the_view_gap(good):
    q = good.extras["gate_inputs"]
    assert 0.0 <= q.view_gap_mm < 0.2  # measured on the good case's views: their noise is taken out
    rep = evaluate_gates(dataclasses.replace(q, view_gap_mm=0.9), GateConfig())
    assert not rep.ok and not rep.checks["view_gap_mm"]["ok"]


def test_unseen_support_point_is_flagged_not_the_module(pouch, pouch_ref):
    # a point on the module's bottom face: the module stands on the table there
    P = pouch.points
    pts = SupportPoints(P.ids + ("under",), np.vstack([P.xyz, [[0.0, 0.0, 0.0]]]))
    res = localize(pouch_ref, pts, views=pouch.views, calibration=pouch.calibration, config=CFG)
    assert res.status == "partial" and res.exit_code == 4
    assert "min_seen_points" in _tripped(res)
    i = res.points.ids.index("under")
    assert res.points.status[i] == "unseen" and "saw nothing" in res.points.reasons[i][0]
    assert res.points.robot is not None  # the module is localized: the other points are given
    under = [p for p in res.quality["per_point"] if p["id"] == "under"][0]
    assert under["seen_points"] < GateConfig().min_seen_points


@pytest.mark.parametrize("fields,gate", [
    ({"max_displacement_mm": 1.0, "max_stack_growth": 0.0}, "max_displacement_mm"),  # the stack grew > 1 mm
    ({"min_rigid_inliers": 10**6}, "rigid_inliers"),
    ({"max_fit_residual_mm": 1e-3}, "fit_residual_mm"),
    ({"min_coverage": 0.9999}, "coverage"),
])
def test_each_threshold_is_live(good, fields, gate):
    q = good.extras["gate_inputs"]
    base = evaluate_gates(q, GateConfig())
    assert base.ok
    rep = evaluate_gates(q, GateConfig(**fields))
    assert not rep.ok and not rep.checks[gate]["ok"] and len(rep.reasons) >= 1


def test_uncertain_points_make_a_partial_result(good):
    q = good.extras["gate_inputs"]
    rep = evaluate_gates(q, GateConfig(max_sigma_mm=1e-3))
    assert rep.ok and rep.status == "partial"  # the module is localized; its points are not certain enough
    assert set(rep.point_status) == {"uncertain"} and all("1-sigma" in r[0] for r in rep.point_reasons)


def test_point_checks_are_the_point_level_ones(good):
    """POINT_CHECKS (what reports count apart from the module gates) are the checks marked per point."""
    from batloc.gates import POINT_CHECKS

    rep = evaluate_gates(good.extras["gate_inputs"], GateConfig())
    assert {k for k, c in rep.checks.items() if c.get("level") == "point"} == set(POINT_CHECKS)


def test_nan_sigma_is_not_accepted(good):
    q = good.extras["gate_inputs"]
    s = q.sigma_mm.copy()
    s[0] = np.nan
    rep = evaluate_gates(dataclasses.replace(q, sigma_mm=s), GateConfig())
    assert not rep.checks["max_sigma_mm"]["ok"]


def test_narrower_module_of_the_same_kind_rejected(pouch):
    """A reference 8 % narrower than the scanned module: the stack fits, the width does not."""
    from batloc.sim import SimConfig, simulate_case

    spec = pouch.module.model_copy(update={"cell_width_mm": pouch.module.cell_width_mm * 0.92})
    other = simulate_case(0, module=spec, config=SimConfig(stride=16, calibration_captures=False))
    ref = build_reference(other.reference_mesh, CFG.reference)
    res = localize(ref, other.points, views=pouch.views, calibration=pouch.calibration, config=CFG)
    assert res.status == "rejected"
    assert "max_lateral_displacement_mm" in _tripped(res), res.quality["gates"]


@pytest.mark.parametrize("field,limit,value,says", [
    ("lateral_shift_mm", "max_lateral_shift_mm", 3.1, "whole module 3.1 mm across the stack axis"),
    ("stack_irregularity_mm", "max_stack_irregularity_mm", 8.7, "departs 8.7 mm from a steady growth"),
    ("lateral_deformation_mm", "max_lateral_deformation_mm", 2.0, "bends the module 2.0 mm across the stack axis"),
    ("stack_strain", "max_stack_strain", 0.33, "compresses part of the stack by 33%"),
    ("section_tilt_deg", "max_section_tilt_deg", 3.4, "turns cross-sections of the stack 3.4 degrees"),
])
def test_a_fit_no_module_can_make_is_rejected(good, field, limit, value, says):
    # a slide of the whole module (missing views), a stack dragged onto a clamp (no --fixture)
    q = good.extras["gate_inputs"]
    assert 0.0 <= getattr(q, field) < getattr(GateConfig(), limit)  # measured on the good case
    rep = evaluate_gates(dataclasses.replace(q, contact_fraction=0.29, **{field: value}), GateConfig())
    assert not rep.ok and not rep.checks[limit]["ok"]
    assert any(says in r for r in rep.reasons)


def test_an_uneven_growth_with_nothing_touching_the_module_has_a_looser_limit(good):
    # a good Table 2 module (17 mm stack change) departs 6.5 mm from a steady growth; held-out case
    # 9393/209, registered a cell off with no contact, 7.5 mm
    q = dataclasses.replace(good.extras["gate_inputs"], contact_fraction=0.0)
    assert evaluate_gates(dataclasses.replace(q, stack_irregularity_mm=6.5), GateConfig()).checks[
        "max_stack_irregularity_mm"]["ok"]
    rep = evaluate_gates(dataclasses.replace(q, stack_irregularity_mm=7.5), GateConfig())
    assert not rep.ok and any("a cell off" in r for r in rep.reasons)


@pytest.mark.slow
@pytest.mark.parametrize("seed,index,up_given", [
    (4242, 37, True),   # two adjacent views missing: slid 3.1 mm, 89 ok points 3 mm off, sigma 0.3 mm
    (9191, 0, False),   # a pallet with jaws not given: dragged 10 mm, 6 ok points 9.6-10.6 mm off
    (6161, 21, False),  # the same kind of case (held out from the choice of that gate): 3 ok points 2.35 mm off
    (9393, 209, False),  # two views missing, registered a cell off, no contact: ok points 10 mm off
    # accepted once decided on contact-free fits (seventh session), ok points 2.1-2.35 mm off with
    # sigma 0.67-0.70 at 10 mm from the jaws: the point gate went from 0.7 to 0.6 mm
    (7373, 29, False),
    (7373, 167, False),
])
def test_held_out_cases_that_were_silently_wrong_are_not_anymore(seed, index, up_given):
    # held-out campaign cases; the gates above were chosen on them
    from batloc.campaign import draw_case, run_case

    rec = run_case(draw_case(seed, index, cylindrical_fraction=0.0, design_fraction=0.0), up_given=up_given)
    assert rec["verdict"] != "silently_wrong"
    assert rec["n_ok"] == 0 or rec["max_ok_error_mm"] < 2.0


@pytest.mark.slow
def test_a_fit_bent_across_the_stack_is_rejected():
    # held-out campaign case 6868/38 (eighth session's draw, cylindrical cells in the mix): a
    # horizontal pouch stack on a pallet in jaws not given, view 5 missing; BCPD++ dragged across
    # the stack and 48 ok welds 2.0-2.5 mm off with sigma 0.3-0.4 mm; max_lateral_deformation_mm
    # was chosen on it. Since the fine stage keeps its neighbour lists 16 loops (8284331) BCPD++ no
    # longer bends this case (0.84 mm; partial, 48 ok welds, the worst 0.94 mm off): whichever fit
    # comes out, a bent one is rejected and an accepted one is right
    from batloc.campaign import draw_case, run_case

    spec = draw_case(6868, 38, design_fraction=0.0)
    assert (spec.orientation, spec.fixture, spec.fixture_given) == ("horizontal", "pallet_jaws", False)
    rec = run_case(spec, up_given=False)
    assert rec["verdict"] != "silently_wrong"
    assert rec["n_ok"] == 0 or rec["max_ok_error_mm"] < 2.0
    if rec["gate_values"]["max_lateral_deformation_mm"] > GateConfig().max_lateral_deformation_mm:
        assert rec["status"] == "rejected" and "max_lateral_deformation_mm" in rec["tripped"]


@pytest.mark.slow
def test_a_lattice_unseen_in_its_middle_is_not_bent():
    # held-out campaign case 4711/230: a horizontal holder of cylindrical cells, view 5 missing,
    # the middle of the holder's columns unseen; the along-stack step along the columns followed
    # the two ends' slopes into it (2.2 mm) and 36 ok welds and cuts were 1.5-2.04 mm off with
    # sigma 0.4 mm, under every gate. StackConfig.for_lattice was chosen on it
    from batloc.campaign import draw_case, run_case

    spec = draw_case(4711, 230, design_fraction=0.0)
    assert (spec.kind, spec.orientation, spec.dropped_views) == ("cylindrical", "horizontal", (5,))
    rec = run_case(spec, up_given=False)
    assert rec["verdict"] in ("correct", "partial")
    assert rec["max_ok_error_mm"] < 1.0


@pytest.mark.slow
def test_a_holder_sheared_along_its_columns_keeps_its_rigid_motion_there():
    # held-out campaign case 1357/20: a vertical holder of cylindrical cells on posts (given),
    # views 5 and 7 missing; BCPD++ sheared it along its columns (2.6 mm at the bottom rows, 1.3 at
    # the top) and the sideways correction kept that motion: 25 ok welds and cuts 2.0-2.77 mm off
    # with sigma 0.33 mm. The rigid motion along the rows' direction alone: no ok point 2 mm off
    from batloc.campaign import draw_case, run_case

    spec = draw_case(1357, 20, design_fraction=0.0)
    assert (spec.kind, spec.orientation, spec.dropped_views) == ("cylindrical", "vertical", (5, 7))
    rec = run_case(spec, up_given=False)
    assert rec["verdict"] in ("correct", "partial")
    assert rec["max_ok_error_mm"] < 2.0


def test_displacement_limit_grows_with_the_stack(good):
    """A support point at one end of a grown stack moves by the whole growth: 30 mm on a 250 mm stack
    (0.12) is plausible, 60 mm (a module type two cells longer) is not; a short stack keeps 25 mm."""
    q = good.extras["gate_inputs"]
    n = len(q.displacement_mm)

    def with_disp(d, length):
        return dataclasses.replace(q, displacement_mm=np.full(n, d), stack_length_mm=length)

    cfg = GateConfig()
    assert evaluate_gates(with_disp(30.0, 250.0), cfg).checks["max_displacement_mm"]["ok"]
    big = evaluate_gates(with_disp(60.0, 250.0), cfg)
    assert not big.checks["max_displacement_mm"]["ok"] and big.checks["max_displacement_mm"]["limit"] == 37.5
    assert "another module type" in " ".join(big.reasons)
    assert not evaluate_gates(with_disp(30.0, 144.0), cfg).checks["max_displacement_mm"]["ok"]  # limit 25 mm


@pytest.mark.slow
@pytest.mark.parametrize("seed,index", [
    (9393, 108),  # the pose kept was a turn of an upside-down TEASER++ pose: "0 inliers", max error 0.73 mm
    (9393, 81),   # a prismatic stack 30.6 mm longer than drawn: refused at 25 mm, max error 0.70 mm
])
def test_held_out_good_cases_refused_for_a_count_or_a_bound_are_accepted(seed, index):
    # held-out campaign 9393 (final code of the fifth session) refused these correct fits; the pose-
    # consistent inlier count and the stack-scaled displacement limit were chosen on its records
    from batloc.campaign import draw_case, run_case

    rec = run_case(draw_case(seed, index, cylindrical_fraction=0.0, design_fraction=0.0), up_given=False)
    assert rec["verdict"] in ("correct", "partial"), rec["reasons"]
    assert rec["max_ok_error_mm"] < 2.0


@pytest.mark.slow
@pytest.mark.parametrize("seed,index", [
    (4242, 179),  # a reference of the 6-cell module for a scan of the 8-cell one: points moved 61 mm
    (4242, 151),  # the 8-cell reference for the 6-cell module: 63 mm
])
def test_a_reference_two_cells_off_is_still_refused(seed, index):
    # the displacement gate alone refused these wrong inputs at 25 mm; at 15 % of the stack it must still
    from batloc.campaign import draw_case, run_case

    rec = run_case(draw_case(seed, index, cylindrical_fraction=0.0, design_fraction=0.0), up_given=True)
    assert rec["verdict"] == "wrong_input_rejected", rec["reasons"]


@pytest.mark.slow
@pytest.mark.parametrize("seed,index,all_ok", [
    (7373, 1, True),     # vertical prismatic stack: its end-for-end rival explained 0.864 of its telling points, the
                         # right pose 0.957 (deformed_min_ratio); max error 0.81 mm
    (7373, 11, False),   # on a pallet in jaws, not given: the deformed check compared fits pulled 20 mm by the jaws
    (7373, 14, True),    # the same kind: put upside down (324 mm off) and refused, now placed right
    (7373, 10, True),    # a pouch on its side: the deformed models decided by 0.67, the fitness capped it at 0.005
    (9393, 59, False),   # a prismatic stack on its side in jaws: accepted without the cap, its side faces were ok
                         # 2.47 mm off; they carry the vertical gap (2.7 mm) now
])
def test_held_out_good_cases_refused_as_ambiguous_are_accepted(seed, index, all_ok):
    # held-out campaigns 7373 and 9393 refused these correct fits by the flip margin alone; the decision's
    # ratio rule, its contact-free fits and the lifted cap were chosen on 7373's records
    from batloc.campaign import draw_case, run_case

    rec = run_case(draw_case(seed, index, cylindrical_fraction=0.0, design_fraction=0.0), up_given=False)
    assert rec["verdict"] in ("correct", "partial"), rec["reasons"]
    assert rec["max_ok_error_mm"] < 2.0
    if all_ok:
        assert rec["verdict"] == "correct"
    assert rec["n_ok"] >= 0.3 * rec["n_points"]


@pytest.mark.slow
@pytest.mark.parametrize("seed,index", [
    (3131, 82),  # on its side, no fixture: the cells' columns taken for the stack; end rows 2.01-2.29 mm off, ok
    (3131, 6),   # vertical, among posts: the vertical gap on the columns' axis made every point uncertain
])
def test_cylindrical_cells_in_a_holder_are_a_lattice(seed, index):
    # held-out campaign 3131 (seventh session); the lattice (both directions corrected) was built on
    # its cylindrical cases
    from batloc.campaign import draw_case, run_case

    rec = run_case(draw_case(seed, index, design_fraction=0.0), up_given=False)
    assert rec["verdict"] in ("correct", "partial"), rec["reasons"]
    assert rec["max_ok_error_mm"] < 1.5
    assert rec["n_ok"] >= 0.9 * rec["n_points"]


@pytest.mark.slow
@pytest.mark.parametrize("index", [
    196,  # on a pallet in jaws, CAD in a random frame: kept upside down (255 mm off) by a margin of 0.157,
          # its rivals all turned about the vertical as well; the best pose turned over end for end is
          # now always a rival
    152,  # standing on its end among posts: every first TEASER++ run failed (best pre-score 0.26, 258 mm
          # off); every orientation now gets the further hypotheses when none fits
])
def test_held_out_modules_placed_wrong_are_placed_right(index):
    # held-out campaign 3131 (seventh session's code); the two rules were built on these cases
    from batloc.campaign import draw_case, run_case

    rec = run_case(draw_case(3131, index, design_fraction=0.0), up_given=False)
    assert rec["verdict"] in ("correct", "partial"), rec["reasons"]
    assert rec["max_ok_error_mm"] < 2.0


def test_stack_strain_tells_a_block_slid_a_cell_pitch_from_an_uneven_growth(rng):
    """A stack of 10 mm cells, each grown by its own -15..+15 %, and the same fit with the lower
    half slid back one pitch (what a clamp not given as --fixture did to held-out case 2468/774):
    the first stays within a cell's tolerance, the second does not, while the straight line of
    stack_irregularity through the support points departs less than its contact limit (4 mm)."""
    from batloc.quality import stack_irregularity, stack_strain

    growth = rng.uniform(-0.15, 0.15, 11)
    edges = np.r_[0.0, np.cumsum(10.0 * (1.0 + growth))]  # cell boundaries after growth

    def grown(z):  # each cell's points scaled with their cell
        c = np.clip((z // 10.0).astype(int), 0, 10)
        return edges[c] + (z - 10.0 * c) * (1.0 + growth[c])

    m = rng.uniform([-50.0, -20.0, 0.0], [50.0, 20.0, 110.0], size=(8000, 3))
    fit = m.copy()
    fit[:, 2] = grown(m[:, 2])
    axis = np.array([0.0, 0.0, 1.0])
    assert stack_strain(m, fit, axis) <= 0.15 + 1e-9 < GateConfig().max_stack_strain
    slid = fit.copy()
    ramp = np.clip((m[:, 2] - 30.0) / 20.0, 0.0, 1.0)  # a smooth field: the slip spread over two cells
    slid[:, 2] -= 9.0 * ramp
    assert stack_strain(m, slid, axis) > GateConfig().max_stack_strain
    pts = np.c_[np.zeros(12), np.zeros(12), np.linspace(0.0, 110.0, 12)]
    pts_slid = pts.copy()
    pts_slid[:, 2] = grown(pts[:, 2]) - 9.0 * np.clip((pts[:, 2] - 30.0) / 20.0, 0.0, 1.0)
    assert stack_irregularity(pts, pts_slid, axis) < GateConfig().max_stack_irregularity_mm


def test_section_tilt_tells_an_end_sheared_along_the_stack_from_uneven_cells(rng):
    """Cells each grown by its own -15..+15 % and bulged at their faces keep the stack's sections
    parallel; the same fit with its lower end sheared along the stack on one side (what BCPD++ did
    where two adjacent views were missing, held-out case 2468/920) turns them by degrees."""
    from batloc.quality import section_tilt

    growth = rng.uniform(-0.15, 0.15, 12)
    edges = np.r_[0.0, np.cumsum(10.0 * (1.0 + growth))]
    m = rng.uniform([-140.0, -50.0, 0.0], [140.0, 50.0, 120.0], size=(30000, 3))
    c = np.clip((m[:, 2] // 10.0).astype(int), 0, 11)
    fit = m.copy()
    fit[:, 2] = edges[c] + (m[:, 2] - 10.0 * c) * (1.0 + growth[c])
    fit[:, 1] += np.sign(m[:, 1]) * 1.5 * (1.0 - (m[:, 0] / 140.0) ** 2)  # faces bulging 1.5 mm
    axis = np.array([0.0, 0.0, 1.0])
    assert section_tilt(m, fit, axis) < 0.2 < GateConfig().max_section_tilt_deg
    sheared = fit.copy()
    sheared[:, 2] -= 6.0 * (m[:, 0] / 140.0) * np.clip((m[:, 2] - 60.0) / 60.0, 0.0, 1.0)  # +-6 mm at the end
    assert section_tilt(m, sheared, axis) > GateConfig().max_section_tilt_deg
