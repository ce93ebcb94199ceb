"""Step 1: the reference cloud (mesh sampling, hidden point removal, outward normals, cache)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from batloc import reference as refmod
from batloc.errors import InputError
from batloc.io import read_cloud, write_mesh
from batloc.reference import (
    ReferenceConfig,
    build_reference,
    reference_viewpoints,
    sample_mesh,
    visible_mask,
    winding_is_outward,
)
from batloc.transforms import apply, rot_z


def box(lo, hi):
    """Closed box, outward counter-clockwise triangles."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    V = np.array([[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])])
    F = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return V, F


BOX = box([-60, -40, 0], [60, 40, 150])


@pytest.fixture(scope="module")
def case():
    from batloc.sim import ModuleSpec, SimConfig, simulate_case

    return simulate_case(0, ModuleSpec.pouch(5), SimConfig(stride=8, calibration_captures=False))


def _mesh_scene(V, F):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(V, np.float32), np.asarray(F, np.uint32))
    return scene


def _raycast_visible(V, F, P, N_out, eyes, max_incidence_deg=85.0):
    """Exact visibility of points P (on the mesh) from camera centres ``eyes`` (ray casting)."""
    import open3d as o3d

    scene = _mesh_scene(V, F)
    vis = np.zeros(len(P), bool)
    for e in eyes:
        d = P - e
        dist = np.linalg.norm(d, axis=1)
        u = d / dist[:, None]
        rays = np.hstack([np.broadcast_to(e, P.shape), u]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        facing = np.einsum("ij,ij->i", N_out, -u) > np.cos(np.deg2rad(max_incidence_deg))
        vis |= (np.abs(t - dist) < 0.05) & facing
    return vis


def test_winding_check():
    V, F = BOX
    assert winding_is_outward(V, F) == 1
    assert winding_is_outward(V, F[:, ::-1]) == -1
    assert winding_is_outward(V, F[:-1]) == 0  # open
    # STL-style duplicated vertices are merged by position
    Vd = V[F].reshape(-1, 3)
    Fd = np.arange(len(Vd)).reshape(-1, 3)
    assert winding_is_outward(Vd, Fd) == 1


@pytest.mark.parametrize("sampling", ["voxel", "poisson"])
def test_sampling_density_and_on_surface(sampling):
    V, F = BOX
    s = 5.0
    cfg = ReferenceConfig(spacing_mm=s, sampling=sampling)
    P, N = sample_mesh(V, F, cfg)
    area = 2 * (120 * 80 + 120 * 150 + 80 * 150)
    assert 0.5 * area / s**2 < len(P) < 1.5 * area / s**2
    d = _mesh_scene(V, F).compute_distance(np.asarray(P, np.float32)).numpy()
    assert d.max() < 1e-3
    nn, _ = cKDTree(P).query(P, 2)
    assert 0.35 * s < np.median(nn[:, 1]) < 1.2 * s
    np.testing.assert_allclose(np.linalg.norm(N, axis=1), 1.0, atol=1e-9)


def test_box_reference_hides_bottom_and_faces_out():
    V, F = BOX
    ref = build_reference((V, F), ReferenceConfig(spacing_mm=2.0))
    k = int(np.argmax([c.up @ [0.0, 0.0, 1.0] for c in ref.candidates]))
    assert ref.candidates[k].up @ [0.0, 0.0, 1.0] > 0.999  # standing on its bottom face is a resting pose
    stand = ref.candidate_cloud(k)
    assert np.all(stand.points[:, 2] > 1e-6)  # standing so, the bottom face is on the table: never seen
    assert np.any(ref.points[:, 2] < 1e-6)  # but lying on another face, it is
    centre = np.array([0.0, 0.0, 75.0])
    assert np.all(np.einsum("ij,ij->i", ref.normals, ref.points - centre) > 0)
    # every side and the top are there
    for axis, val in ((0, 60), (0, -60), (1, 40), (1, -40), (2, 150)):
        assert np.sum(np.abs(ref.points[:, axis] - val) < 1e-6) > 100


def test_inconsistent_winding_still_outward():
    V, F = BOX
    F2 = F.copy()
    F2[::3] = F2[::3, ::-1]  # a third of the triangles flipped
    assert winding_is_outward(V, F2) == 0
    ref = build_reference((V, F2), ReferenceConfig(spacing_mm=2.0))
    centre = np.array([0.0, 0.0, 75.0])
    assert np.mean(np.einsum("ij,ij->i", ref.normals, ref.points - centre) > 0) > 0.99


def test_a_mesh_wound_inward_drops_the_same_touching_faces(case):
    """The samples hidden on faces that touch another part (cell on cell, terminal under busbar)
    do not depend on which way the CAD export wound its triangles."""
    from batloc.reference import _touching_faces

    V, F = case.reference_mesh
    P, N = sample_mesh(V, F, ReferenceConfig(spacing_mm=2.0))  # the twin winds outward: N outward
    out = _touching_faces(V, F, P, N, 1)
    assert 0.05 < out.mean() < 0.9  # a module's parts touch
    np.testing.assert_array_equal(_touching_faces(V, F[:, ::-1], P, N, -1), out)
    cfg = ReferenceConfig(spacing_mm=2.0)
    n_out = len(sample_mesh(V, F, cfg, drop_touching=1)[0])
    n_in = len(sample_mesh(V, F[:, ::-1], cfg, drop_touching=-1)[0])
    assert abs(n_in - n_out) < 0.02 * n_out  # (the samples themselves differ: the triangles' corners are reordered)


@pytest.fixture(scope="module")
def twin_samples(case):
    """CAD samples at 2 mm and the exact ray-cast truth from the twin's own camera positions."""
    V, F = case.reference_mesh
    assert winding_is_outward(V, F) == 1
    P, N = sample_mesh(V, F, ReferenceConfig(spacing_mm=2.0))
    T_oc = case.object_to_camera
    r2o = case.reference_to_object
    eyes = [apply(np.linalg.inv(r2o) @ rot_z(-a) @ np.linalg.inv(T_oc), np.zeros((1, 3)))[0]
            for a, _ in case.views]
    return P, N, _raycast_visible(V, F, P, N, eyes)


@pytest.mark.parametrize("visibility, min_precision, min_recall", [("hpr", 0.97, 0.9), ("raycast", 0.98, 0.93)])
def test_kept_points_are_what_the_twin_camera_sees(case, twin_samples, visibility, min_precision, min_recall):
    """Visibility from the configured viewpoints vs exact ray casting from the twin's own camera positions."""
    V, F = case.reference_mesh
    P, N, truth = twin_samples
    cfg = ReferenceConfig(spacing_mm=2.0, visibility=visibility)
    vis, N_out, _ = visible_mask(P, N, reference_viewpoints(V, cfg), cfg, outward=True, mesh=(V, F))
    np.testing.assert_array_equal(N_out, N)
    precision = np.mean(truth[vis])
    recall = np.mean(vis[truth])
    assert 0.1 < vis.mean() < 0.9  # the CAD holds inner faces (cell on cell) no camera sees
    assert precision > min_precision, precision
    assert recall > min_recall, recall


def test_cache_hit_and_key(tmp_path, monkeypatch):
    V, F = BOX
    cfg = ReferenceConfig(spacing_mm=4.0)
    a = build_reference((V, F), cfg, cache_dir=tmp_path)
    files = list(tmp_path.glob("reference-*.ply"))
    assert len(files) == 1

    def boom(*_a, **_k):
        raise AssertionError("cache miss")

    monkeypatch.setattr(refmod, "_from_mesh", boom)
    b = build_reference((V, F), cfg, cache_dir=tmp_path)
    np.testing.assert_allclose(a.points, b.points, atol=1e-5)
    np.testing.assert_allclose(a.normals, b.normals, atol=1e-5)
    with pytest.raises(AssertionError, match="cache miss"):  # other settings: another key
        build_reference((V, F), ReferenceConfig(spacing_mm=5.0), cache_dir=tmp_path)
    with pytest.raises(AssertionError, match="cache miss"):  # another mesh: another key
        build_reference((V * 1.01, F), cfg, cache_dir=tmp_path)


def test_scanned_reference_uses_step2(case):
    ref = build_reference(case.scan, object_to_camera=case.object_to_camera)
    assert ref.normals is not None and len(ref) > 0.5 * len(case.scan)
    # outward: a merged scan's normals point away from the module's centre (camera frame)
    c = apply(case.reference_to_camera, np.array([[0.0, 0.0, case.module.height_mm / 2]]))[0]
    assert np.mean(np.einsum("ij,ij->i", ref.normals, ref.points - c) > 0) > 0.9


def test_errors_and_cli(tmp_path):
    V, F = BOX
    with pytest.raises(InputError, match="metres"):
        build_reference((V / 1000.0, F))
    with pytest.raises(InputError, match="reference source"):
        build_reference(42)
    from batloc.cli import main

    stl = tmp_path / "box.stl"
    write_mesh(stl, V, F)
    out = tmp_path / "ref.ply"
    cache = tmp_path / "cache"
    assert main(["reference", str(stl), "--out", str(out), "--spacing", "4", "--cache", str(cache), "-q"]) == 0
    r = read_cloud(out)
    assert len(r) > 500 and r.normals is not None
    assert len(list(cache.glob("*.ply"))) == 1
    assert main(["reference", str(tmp_path / "missing.stl"), "--out", str(out)]) == 2
