"""The digital twin: geometry, deformation truth, captures, merged scan, determinism."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from batloc.sim import ModuleSpec, SimConfig, simulate_case, small_case
from batloc.sim._camera import make_scene
from batloc.transforms import apply, is_rigid, rot_z


def _mesh_distance(V, F, pts):
    import open3d as o3d

    scene = make_scene([(V, F)])
    return scene.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


@pytest.fixture(scope="module", params=["pouch", "prismatic"])
def case(request):
    # stride 3: the default camera density, so the merged scan is as dense as a default case's
    return small_case(seed=5, kind=request.param, stride=3)


def test_small_case_is_small_and_has_everything():
    c = small_case(seed=1, kind="prismatic")
    assert c.module.kind == "prismatic" and c.turntable_captures is None and c.handeye_captures is None
    assert len(c.views) == 8 and len(c.view_is_module) == 8
    assert all(len(v) == len(m) == len(cl) for (_, v), m, cl in zip(c.views, c.view_is_module, c.view_clean))
    assert len(c.points) == len(c.truth.ids) == len(c.points_deformed)
    assert c.timings_s["total"] < 5.0  # < 1 s on an idle core; generous for a busy shared machine


def test_support_points_lie_on_cad_and_deformed_meshes(case):
    V, F = case.reference_mesh
    assert np.max(_mesh_distance(V, F, case.points.xyz)) < 1e-3
    Vd, Fd = case.deformed_mesh
    # the deformed mesh is the vertex-wise deformation; its facets follow the smooth map to ~0.05 mm
    assert np.max(_mesh_distance(Vd, Fd, case.points_deformed)) < 0.05
    assert set(case.points.paths) >= {""} and any(p.startswith("mill_") for p in case.points.paths)
    assert any(p.startswith("seam_") for p in case.points.paths)
    assert any(i.startswith("weld_bb") for i in case.points.ids)


def test_visible_truth_points_lie_on_the_scan(case):
    tree = cKDTree(case.scan.points)
    d, _ = tree.query(case.truth.camera[case.truth.visible])
    assert case.truth.visible.mean() > 0.8
    # ~1.2 mm pixel footprint at stride 3: most points have a return well within 1 mm; points seen
    # only at oblique incidence (sparser sampling) within 1.5 mm
    assert np.quantile(d, 0.9) < 1.0 and np.max(d) < 1.5, f"nearest-scan distances {np.sort(d)[-5:]} mm"
    n = [len(i) for i in tree.query_ball_point(case.truth.camera, 3.0)]
    np.testing.assert_array_equal(case.truth.scan_support, n)
    assert np.all(case.truth.scan_support[case.truth.visible] >= 1)


def test_scan_is_views_merged_with_true_calibration(case):
    o2c = case.calibration.object_to_camera
    parts = [apply(o2c @ rot_z(-a) @ np.linalg.inv(o2c), c.points[m])
             for (a, c), m in zip(case.views, case.view_is_module)]
    np.testing.assert_allclose(np.concatenate(parts), case.scan.points, atol=1e-9)
    n = len(case.scan)
    assert 100_000 < n < 500_000


def test_clean_module_hits_follow_the_turntable_model(case):
    """A noise-free module return at angle a maps back onto the deformed mesh through
    object_to_camera @ Rz(a) (the contract's turntable model) and the true placement."""
    Vd, Fd = case.deformed_mesh
    o2c, r2o = case.calibration.object_to_camera, case.reference_to_object
    for (a, _), clean, m in list(zip(case.views, case.view_clean, case.view_is_module))[::3]:
        T_cam_to_ref = np.linalg.inv(o2c @ rot_z(a) @ r2o)
        p_ref = apply(T_cam_to_ref, clean[m][::50])
        assert np.max(_mesh_distance(Vd, Fd, p_ref)) < 0.01


def test_object_frame_convention(case):
    """Object +x is the horizontal projection of the axis->camera direction at angle 0."""
    o2c = case.calibration.object_to_camera
    assert is_rigid(o2c) and is_rigid(case.calibration.camera_to_robot) and is_rigid(case.reference_to_object)
    centre = np.linalg.inv(o2c)[:3, 3]
    assert abs(centre[1]) < 1e-6 and centre[0] > 300 and centre[2] > 100
    dist = np.linalg.norm(centre - [0, 0, case.module.height_mm / 2])
    assert dist == pytest.approx(case.params["camera"]["working_distance_mm"], rel=1e-6)
    assert dist >= case.config.working_distance_mm - 1e-9
    el = np.degrees(np.arctan2(centre[2] - case.module.height_mm / 2, centre[0]))
    assert 25 <= el <= 35
    assert 3.0 <= case.params["offset_mm"]["norm"] <= 20.0
    assert 0.0 <= case.params["yaw_deg"] < 360.0
    np.testing.assert_allclose(case.reference_to_object[2, 3], 0.0)  # stands on the table top


def test_noise_dropout_and_flying_pixels(case):
    cfg = case.config
    err = np.concatenate([np.linalg.norm(c.points - cl, axis=1)[m & ~f] for (_, c), cl, m, f in
                          zip(case.views, case.view_clean, case.view_is_module, case.view_flying)])
    assert 0.05 < np.median(err) < 0.2  # sigma 0.1 along the ray, growing at oblique incidence
    assert np.max(err) < 10 * cfg.noise_max_factor * cfg.depth_noise_mm
    fly = np.concatenate(case.view_flying)
    assert fly.mean() == pytest.approx(cfg.flying_pixel_fraction, rel=0.2)
    ferr = np.concatenate([np.linalg.norm(c.points - cl, axis=1)[f] for (_, c), cl, f in
                           zip(case.views, case.view_clean, case.view_flying)])
    assert np.median(ferr) > 1.0  # flying pixels leave the surface
    n_bg = sum(int((~m).sum()) for m in case.view_is_module)
    assert n_bg > len(case.scan)  # table top and clamp posts are in the captures


def test_deformation_follows_cell_scales(case):
    d, spec = case.deformation, case.module
    t = spec.cell_thickness_mm
    sum_change = float(np.sum((d.cell_scales - 1.0) * t))
    assert d.stack_length_change_mm == pytest.approx(sum_change, abs=1e-9)
    tol = case.config.thickness_tolerance
    assert np.all(np.abs(d.cell_scales - 1) <= tol + 1e-12)
    V, _ = case.reference_mesh
    Vd, _ = case.deformed_mesh
    kinds = np.asarray(case.part_kinds)
    vpart = np.empty(len(V), int)
    vpart[case.reference_mesh[1].ravel()] = np.repeat(case.reference_part_ids, 3)
    top = kinds[vpart] == "end_plate_top"
    bottom = kinds[vpart] == "end_plate_bottom"
    np.testing.assert_allclose(Vd[top] - V[top], np.tile([0, 0, sum_change], (top.sum(), 1)), atol=1e-9)
    np.testing.assert_allclose(Vd[bottom], V[bottom], atol=1e-12)
    # the mid-height of cell c rises by the changes of the cells below it plus half its own
    for i, pid in enumerate(case.points.ids):
        if pid.startswith("weld_bb"):
            c = int(pid.split("_c")[1][:2])
            want = np.sum((d.cell_scales[:c] - 1) * t) + (d.cell_scales[c] - 1) * t / 2
            assert case.points_deformed[i, 2] - case.points.xyz[i, 2] == pytest.approx(want, abs=1e-9)
    # the bulge: mid-stack side faces move outward by up to the drawn amplitude, 0.5..2 mm
    disp = np.linalg.norm(case.points_deformed - case.points.xyz, axis=1)
    assert disp.max() > 0.5


def test_deform_map_uses_the_nearest_part(case):
    np.testing.assert_allclose(case.deform(case.points.xyz), case.points_deformed, atol=1e-9)
    # a query off the support points: cell side-face points move by the stack map and the bulge
    V, F = case.reference_mesh
    on_cells = np.asarray(case.part_kinds)[case.reference_part_ids] == "cell"
    q = V[np.unique(F[on_cells])][::97]
    assert np.all(np.asarray(case.part_kinds)[case.part_of(q)] != "end_plate_top")
    assert np.all(np.isfinite(case.deform(q)))


def test_deterministic_for_a_seed():
    a, b = small_case(seed=7, kind="pouch"), small_case(seed=7, kind="pouch")
    np.testing.assert_array_equal(a.scan.points, b.scan.points)
    np.testing.assert_array_equal(a.truth.robot, b.truth.robot)
    np.testing.assert_array_equal(a.deformation.cell_scales, b.deformation.cell_scales)
    c = small_case(seed=8, kind="pouch")
    assert not np.array_equal(a.deformation.cell_scales[:3], c.deformation.cell_scales[:3])


def test_module_drawn_from_the_seed_and_explicit_specs():
    kinds = {simulate_case(s, config=SimConfig(stride=16, calibration_captures=False, n_views=2)).module.kind
             for s in range(6)}
    assert kinds == {"pouch", "prismatic"}
    spec = ModuleSpec.prismatic(n_cells=6)
    c = simulate_case(0, spec, SimConfig(stride=16, calibration_captures=False, n_views=2))
    assert c.module == spec and c.module.height_mm == pytest.approx(6 * 26 + 5 * 1.5 + 30)
    with pytest.raises(ValueError):
        ModuleSpec(kind="round")


def test_small_case_matches_simulate_case_for_a_seed():
    a = small_case(seed=4, kind="prismatic", stride=16, n_views=2)
    b = simulate_case(4, config=SimConfig(stride=12, n_views=3, calibration_captures=False), kind="prismatic")
    assert a.module == b.module
    np.testing.assert_array_equal(a.deformation.cell_scales, b.deformation.cell_scales)
    np.testing.assert_array_equal(a.reference_to_object, b.reference_to_object)
    np.testing.assert_array_equal(a.calibration.object_to_camera, b.calibration.object_to_camera)
