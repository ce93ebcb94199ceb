"""Step 2: per-view preprocessing and merging, measured on the digital twin and small synthetic scenes."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from batloc.acquisition import (
    Merger,
    PreprocessConfig,
    looks_merged,
    merge_views,
    preprocess_scan,
    preprocess_view,
    voxel_downsample,
)
from batloc.acquisition._neighbours import knn_stats
from batloc.errors import InputError
from batloc.io import Calibration, Cloud, read_cloud, write_calibration, write_cloud, write_views
from batloc.transforms import apply, make_transform


@pytest.fixture(scope="module")
def case():
    from batloc.sim import small_case

    return small_case(0, stride=8)


@pytest.fixture(scope="module")
def merged(case):
    return merge_views(case.views, case.object_to_camera)


def _true_surface_distance(case, points_cam0):
    """Distance (mm) of camera-frame (angle 0) points to the deformed module's true surface."""
    import open3d as o3d

    V, F = case.deformed_mesh
    Vc = apply(case.reference_to_camera, V).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(Vc, F.astype(np.uint32))
    return scene.compute_distance(o3d.core.Tensor(points_cam0.astype(np.float32))).numpy()


def _raw_labels(case):
    raw = np.concatenate([apply(case.view_to_camera0(a), c.points) for a, c in case.views])
    return cKDTree(raw), np.concatenate(case.view_is_module)


def test_knn_stats_exact_against_kdtree(rng):
    P = rng.uniform(0, 60, (3000, 3))
    P[:, 2] *= 0.005  # a thin noisy slab: a surface-like cloud
    k, cell = 8, 4.0
    mean_d, N = knn_stats(P, k, cell)
    d, idx = cKDTree(P).query(P, k + 1)
    covered = d[:, k] < cell
    assert covered.mean() > 0.9
    np.testing.assert_allclose(mean_d[covered], d[covered, 1:].mean(axis=1), rtol=1e-12)
    # the normal is the PCA normal of the point and its k neighbours
    for i in np.flatnonzero(covered)[:50]:
        X = P[idx[i]]
        w, U = np.linalg.eigh(np.cov(X.T))
        assert abs(np.dot(U[:, 0], N[i])) > 1 - 1e-6
    assert np.median(np.abs(N[:, 2])) > 0.95
    # an isolated point counts its missing neighbours as far: it gets the largest statistic
    Q = np.vstack([P, [[30.0, 30.0, 50.0]]])
    md, _ = knn_stats(Q, k, cell)
    assert md[-1] == md.max() and md[-1] >= 2 * cell - 1e-9


def test_voxel_downsample_centroids(rng):
    P = rng.uniform(0, 10, (1000, 3))
    N = np.tile([0.0, 0.0, 1.0], (1000, 1))
    C, Nc, inv = voxel_downsample(P, 5.0, N)
    assert len(C) == 8
    for v in range(len(C)):
        np.testing.assert_allclose(C[v], P[inv == v].mean(axis=0))
    np.testing.assert_allclose(Nc, np.tile([0.0, 0.0, 1.0], (8, 1)))


def test_merge_matches_true_merge(case, merged):
    """Merged cloud vs the twin's true merge and true surface; module kept, background gone."""
    P = merged.cloud.points
    d_surf = _true_surface_distance(case, P)
    sigma = case.config.depth_noise_mm
    assert d_surf.mean() < 2 * sigma, d_surf.mean()
    assert np.mean(d_surf < 1.0) > 0.99  # flying pixels left near depth edges (coarse stride 8)
    d_merge, _ = cKDTree(case.scan.points).query(P)
    assert d_merge.mean() < 2 * sigma
    tree, is_mod = _raw_labels(case)
    _, i = tree.query(P)
    leftovers = int((~is_mod[i]).sum())
    assert leftovers <= 0.002 * len(P), leftovers  # table, clamp posts, flying pixels
    # the clamp posts (background above the table) are in the crop volume: DBSCAN must drop them
    raw_obj = apply(np.linalg.inv(case.object_to_camera), tree.data)
    posts = ~is_mod & (raw_obj[:, 2] > 5.0) & (np.hypot(raw_obj[:, 0], raw_obj[:, 1]) < 250.0)
    assert posts.sum() > 500  # the twin really has them in view
    assert int(posts[i].sum()) <= 0.001 * len(P)
    # coverage: the true merge is (nearly) all within 2 mm of the result
    d_cov, _ = cKDTree(P).query(case.scan.points)
    assert np.mean(d_cov < 2.0) > 0.98
    assert merged.n_points["module"] == len(P) < merged.n_points["homogenised"] <= merged.n_points["merged"]


def test_merged_normals_point_outward(case, merged):
    """Each normal faces the camera of the view that saw it: outward on the module."""
    import open3d as o3d

    V, F = case.deformed_mesh
    Vc = apply(case.reference_to_camera, V).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(Vc, F.astype(np.uint32))
    ans = scene.compute_closest_points(o3d.core.Tensor(merged.cloud.points.astype(np.float32)))
    n_true = ans["primitive_normals"].numpy()  # the twin's triangles are wound outward
    cos = np.einsum("ij,ij->i", merged.cloud.normals, n_true)
    assert np.mean(cos > 0.0) > 0.98
    assert np.median(cos) > 0.98


def test_streaming_equals_batch_and_timings(case, merged):
    m = Merger(case.object_to_camera)
    for a, c in case.views:
        v = m.add_view(c, a)
        assert v.n_points["inliers"] == len(v.cloud) <= v.n_points["raw"]
    res = m.finish()
    np.testing.assert_allclose(res.cloud.points, merged.cloud.points)
    assert res.n_views == len(case.views)
    assert res.view_angles_deg == tuple(float(a) for a, _ in case.views) == merged.view_angles_deg
    t = res.timings_s
    assert t["preprocessing"] > 0 and t["merging"] > 0
    # latency after the last view = its preprocessing + the merge (not the whole acquisition)
    lat = res.time_left_after_last_view_s
    assert t["homogenise"] + t["dbscan"] <= lat <= v.timings_s["total"] + t["merging"] + 0.05
    assert lat < t["preprocessing"] + t["merging"]
    with pytest.raises(RuntimeError):
        m.add_view(case.views[0][1], 0.0)


def test_merge_so_far_then_more_views(case, merged):
    """``so_far`` merges the views added so far as ``finish`` would, and the merger takes more."""
    m = Merger(case.object_to_camera)
    for a, c in case.views[:-1]:
        m.add_view(c, a)
    part = m.so_far()
    want = merge_views(case.views[:-1], case.object_to_camera)
    np.testing.assert_array_equal(part.cloud.points, want.cloud.points)
    assert part.n_views == len(case.views) - 1
    m.add_view(case.views[-1][1], case.views[-1][0])
    np.testing.assert_array_equal(m.finish().cloud.points, merged.cloud.points)


def test_wrong_turntable_direction_is_visible(case):
    """The rotation convention matters: merging with the opposite angle sign smears the module."""
    bad = merge_views([(-a, c) for a, c in case.views], case.object_to_camera)
    d = _true_surface_distance(case, bad.cloud.points)
    assert d.mean() > 2.0


def test_filter_first_gives_the_same_accuracy(case, merged):
    alt = merge_views(case.views, case.object_to_camera, PreprocessConfig(order="filter_first"))
    a = _true_surface_distance(case, alt.cloud.points).mean()
    b = _true_surface_distance(case, merged.cloud.points).mean()
    assert abs(a - b) < 0.05


def test_table_removed_and_crop_respected(case, merged):
    q = apply(np.linalg.inv(case.object_to_camera), merged.cloud.points)
    cfg = PreprocessConfig()
    assert q[:, 2].min() > cfg.table_margin_mm - 0.5
    assert np.hypot(q[:, 0], q[:, 1]).max() < cfg.crop_radius_mm


def test_scan_mode_single_capture_and_merged(case):
    a, view = case.views[0]
    assert not looks_merged(view.points)
    assert looks_merged(case.scan.points)
    one = preprocess_scan(view, case.object_to_camera)
    # a capture's normals face the camera at the origin
    assert np.mean(np.einsum("ij,ij->i", one.cloud.normals, -one.cloud.points) > 0) > 0.99
    tree = cKDTree(view.points)
    _, i = tree.query(one.cloud.points)
    assert np.mean(case.view_is_module[0][i]) > 0.995
    full = preprocess_scan(case.scan, case.object_to_camera)
    d = _true_surface_distance(case, full.cloud.points)
    assert d.mean() < 2 * case.config.depth_noise_mm
    assert full.n_views == 1 and full.n_points["module"] > 0.9 * len(case.scan) * 0.5
    assert one.view_angles_deg == full.view_angles_deg == ()  # which views a scan came from is not known


def test_errors():
    T = np.eye(4)
    with pytest.raises(InputError, match="no views"):
        Merger(T).finish()
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(InputError, match="object_to_camera"):
        Merger(bad)
    far = Cloud(np.random.default_rng(0).uniform(5000, 6000, (100, 3)))
    with pytest.raises(InputError, match="crop volume"):
        preprocess_view(far, make_transform(t=[0, 0, 0]))
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        preprocess_view(Cloud(np.zeros((10, 2))), None)


def test_cli_merge(tmp_path, case):
    from batloc.cli import main

    views = tmp_path / "views"
    write_views(views, case.views[:4])
    cal = tmp_path / "calibration.json"
    write_calibration(cal, Calibration(object_to_camera=case.object_to_camera))
    out = tmp_path / "merged.ply"
    assert main(["merge", "--views", str(views), "--calibration", str(cal), "--out", str(out), "-q"]) == 0
    c = read_cloud(out)
    assert len(c) > 1000 and c.normals is not None
    # a calibration without object_to_camera: exit 2, no output
    cal2 = tmp_path / "robot_only.json"
    cal2.write_text(json.dumps({"units": "mm", "camera_to_robot": np.eye(4).tolist()}))
    out2 = tmp_path / "m2.ply"
    assert main(["merge", "--views", str(views), "--calibration", str(cal2), "--out", str(out2)]) == 2
    assert not out2.exists()
    # --scan
    scan = tmp_path / "scan.ply"
    write_cloud(scan, case.scan)
    out3 = tmp_path / "m3.ply"
    assert main(["merge", "--scan", str(scan), "--calibration", str(cal), "--out", str(out3), "-q"]) == 0
    assert len(read_cloud(out3)) > 1000
    assert main(["merge", "--out", str(out3)]) == 2  # neither --views nor --scan


def test_view_angle_filter_drops_edge_on_points(case):
    """The veil filter removes points whose normal is across the line of sight, and no good ones."""
    a, view = case.views[1]
    base = preprocess_view(view, case.object_to_camera)
    strict = preprocess_view(view, case.object_to_camera, PreprocessConfig(max_view_angle_deg=60.0))
    assert len(strict.cloud) < len(base.cloud)
    P, N = strict.cloud.points, strict.cloud.normals
    cos = np.einsum("ij,ij->i", N, -P) / np.linalg.norm(P, axis=1)
    assert cos.min() >= np.cos(np.deg2rad(60.0)) - 1e-9


def _true_normals(case, points_cam0):
    """Outward unit normal (K, 3) of the true deformed surface's nearest triangle (camera frame)."""
    import open3d as o3d

    V, F = case.deformed_mesh
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(apply(case.reference_to_camera, V)),
                                     o3d.utility.Vector3iVector(F))
    mesh.compute_triangle_normals()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    tri = scene.compute_closest_points(o3d.core.Tensor(np.asarray(points_cam0, np.float32)))["primitive_ids"]
    return np.asarray(mesh.triangle_normals)[tri.numpy()]


@pytest.mark.parametrize("seed,kind", [(0, "prismatic"), (2, "pouch")])
def test_merged_scan_normals_point_outward(seed, kind):
    """A scan merged elsewhere (``--scan``) lost which view saw each point: its normals' signs come
    from the view centres and a local vote, not from the turntable axis alone, whose sign is wrong
    on faces that look toward the axis (terminals, steps) and misled the along-stack step into
    larger sigmas than the same case's views gave (docs/pipeline.md)."""
    from batloc.sim import small_case

    case = small_case(seed, kind=kind, stride=4)
    old_rule = PreprocessConfig(scan_orient_margin=2.0, scan_orient_vote_rounds=0)  # away from the axis only
    inward = {}
    for name, cfg in (("axis", old_rule), ("views", PreprocessConfig())):
        res = preprocess_scan(case.scan, case.object_to_camera, cfg)
        n_true = _true_normals(case, res.cloud.points)
        inward[name] = float(np.mean(np.einsum("ij,ij->i", res.cloud.normals, n_true) < 0))
    per_view = merge_views(case.views, case.object_to_camera).cloud
    inward["per_view"] = float(np.mean(np.einsum("ij,ij->i", per_view.normals, _true_normals(case, per_view.points))
                                       < 0))
    assert inward["views"] < 0.03 and inward["views"] < 0.5 * inward["axis"], inward
    assert inward["views"] < inward["per_view"] + 0.02, inward


def test_segmented_scan_keeps_the_module_bottom(case, merged):
    """A scan merged and segmented elsewhere has no table: the table refit must not take the
    module's lower walls for one (it cut 2.5 mm off the bottom, and --scan covered less of the
    module than --views on the same captures)."""
    cfg = PreprocessConfig()
    z_scan = apply(np.linalg.inv(case.object_to_camera), preprocess_scan(case.scan, case.object_to_camera).cloud.points)
    z_views = apply(np.linalg.inv(case.object_to_camera), merged.cloud.points)
    assert z_scan[:, 2].min() < cfg.table_margin_mm + 1.0, z_scan[:, 2].min()
    assert abs(z_scan[:, 2].min() - z_views[:, 2].min()) < 0.5, (z_scan[:, 2].min(), z_views[:, 2].min())


def test_localize_uses_the_angles_a_merger_merged(case, merged):
    """``localize(merged=)`` sees the views where the Merger's result says they were taken (the
    view centres for visibility and contact), not the default eight."""
    import dataclasses

    from batloc.config import PipelineConfig
    from batloc.pipeline import _acquire_scene

    def angles(m):
        return _acquire_scene(None, None, m, case.calibration, None, PipelineConfig(), lambda _: None).view_angles_deg

    assert angles(merged) == [float(a) for a, _ in case.views]
    assert angles(dataclasses.replace(merged, view_angles_deg=(0.0, 120.0, 240.0))) == [0.0, 120.0, 240.0]
    assert angles(dataclasses.replace(merged, view_angles_deg=())) == [45.0 * k for k in range(8)]


def test_view_gap_measures_misaligned_views_beyond_the_noise():
    """Two views of the same box faces: merged right, they agree to within the noise (the gap
    beyond it is near 0 whatever the noise); one shifted 1.5 mm, the gap is the shift along the
    faces' normals."""
    from batloc.acquisition import view_gap

    rng = np.random.default_rng(3)

    def faces(n, noise):
        P, N = [], []
        for axis in range(3):  # three faces of a box, 120 mm wide, normals +x, +y, +z
            f = rng.uniform(-60.0, 60.0, (n, 3))
            f[:, axis] = 60.0 + rng.normal(0.0, noise, n)
            P.append(f)
            N.append(np.tile(np.eye(3)[axis], (n, 1)))
        return np.concatenate(P), np.concatenate(N)

    for noise in (0.05, 0.3):
        (Pa, Na), (Pb, Nb) = faces(6000, noise), faces(6000, noise)
        assert view_gap([Pa, Pb], [Na, Nb], [0.0, 45.0]) < 0.1
        shifted = Pb + 1.5 * np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0)  # 0.87 mm along each face's normal
        assert view_gap([Pa, shifted], [Na, Nb], [0.0, 45.0]) == pytest.approx(1.5 / np.sqrt(3.0), abs=0.15)
    assert np.isnan(view_gap([Pa], [Na], [0.0]))
    assert np.isnan(view_gap([Pa, Pb], [Na, Nb], [0.0, 180.0]))  # views too far apart to overlap
    # kept between calls on a growing list of views (a Merger after each view): the same answer
    (Pc, Nc) = faces(6000, 0.3)
    memo: dict = {}
    for n in (2, 3):
        P, N, a = [Pa, shifted, Pc][:n], [Na, Nb, Nc][:n], [0.0, 45.0, 90.0][:n]
        assert view_gap(P, N, a, cache=memo) == view_gap(P, N, a)
    assert sum(k[0] == "pair" for k in memo) == 2  # (0, 1) computed once, then (1, 2)
