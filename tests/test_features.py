"""FPFH features and feature-space matching."""
from __future__ import annotations

import numpy as np
import pytest

from batloc.errors import InputError
from batloc.io import Cloud
from batloc.registration.features import FeatureConfig, compute_features, match_features

from _module_fixture import module_mesh, sample
from _teaser_synth import random_rotation


@pytest.fixture(scope="module")
def module_points():
    return sample(module_mesh(), 40000, 5, False, 0.0, np.random.default_rng(0))


def test_downsample_and_shapes(module_points):
    cfg = FeatureConfig(voxel_mm=8.0)
    f = compute_features(Cloud(module_points), cfg)
    assert f.descriptors.shape == (len(f), 33) and f.points.shape == (len(f), 3)
    np.testing.assert_allclose(np.linalg.norm(f.normals, axis=1), 1.0, atol=1e-6)
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(module_points))
    assert len(f) == len(pcd.voxel_down_sample(8.0).points)  # one point per occupied 8 mm voxel
    assert 500 < len(f) < 10000
    # outward normals: on the +x face they point to +x
    face = f.points[:, 0] > 149.0
    assert np.mean(f.normals[face, 0] > 0.3) > 0.95


def test_descriptors_are_rigid_invariant_and_matching_finds_true_pairs(module_points, rng):
    cfg = FeatureConfig(voxel_mm=8.0, max_correspondences=100000)
    R = random_rotation(rng)
    t = np.array([100.0, -50.0, 700.0])
    f1 = compute_features(module_points, cfg)
    f2 = compute_features(module_points @ R.T + t, cfg)
    c = match_features(f1, f2, cfg)
    assert len(c) > 100
    err = np.linalg.norm(f1.points[c.src_idx] @ R.T + t - f2.points[c.dst_idx], axis=1)
    assert np.mean(err < 3 * cfg.voxel_mm) > 0.1          # chance: about 1 %
    assert np.all(np.diff(c.distance) >= 0)


def test_mutual_top_k_and_cap(module_points):
    base = dict(voxel_mm=10.0, max_correspondences=100000)
    f1 = compute_features(module_points, FeatureConfig(**base))
    other = sample(module_mesh(), 40000, 6, False, 0.1, np.random.default_rng(1))
    f2 = compute_features(other, FeatureConfig(**base))
    plain = match_features(f1, f2, FeatureConfig(**base, mutual=False))
    mutual = match_features(f1, f2, FeatureConfig(**base, mutual=True))
    assert len(plain) == len(f1)
    pairs = set(zip(plain.src_idx.tolist(), plain.dst_idx.tolist()))
    assert set(zip(mutual.src_idx.tolist(), mutual.dst_idx.tolist())) <= pairs
    assert len(mutual) < len(plain)
    top3 = match_features(f1, f2, FeatureConfig(**base, mutual=False, top_k=3))
    assert len(top3) == 3 * len(f1)
    capped = match_features(f1, f2, FeatureConfig(voxel_mm=10.0, mutual=False, max_correspondences=50))
    assert len(capped) == 50
    np.testing.assert_allclose(capped.distance, np.sort(plain.distance)[:50])


def test_bad_clouds():
    with pytest.raises(InputError):
        compute_features(np.zeros((0, 3)))
    with pytest.raises(InputError, match="voxel"):
        compute_features(np.random.default_rng(0).random((50, 3)), FeatureConfig(voxel_mm=5.0))
