"""The grid DBSCAN (batloc.acquisition._dbscan) against Open3D's ``cluster_dbscan``: the same
clusters, numbered alike, on seeded clouds of blobs, surfaces and noise; labels differ only where
DBSCAN itself is order-dependent (a border point within eps of two clusters' core points)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree


def _cloud(rng):
    n = int(rng.integers(50, 3000))
    parts = [rng.normal(rng.uniform(-50, 50, 3), rng.uniform(1, 8), (n // 4, 3)) for _ in range(4)]
    u, v = rng.uniform(0, 60, (2, n // 3))
    parts.append(np.column_stack([u, v, 0.05 * rng.standard_normal(len(u))]))  # a face, as scans have
    parts.append(rng.uniform(-80, 80, (n // 5, 3)))  # noise
    return np.vstack(parts)


@pytest.mark.parametrize("seed", range(12))
def test_grid_dbscan_gives_open3d_clusters(seed):
    from batloc.acquisition._cluster import dbscan
    from batloc.acquisition._dbscan import grid_dbscan

    rng = np.random.default_rng(seed)
    X = _cloud(rng)
    eps, m = float(rng.uniform(1.0, 6.0)), int(rng.integers(2, 12))
    ours, o3d = grid_dbscan(X, eps, m), dbscan(X, eps, m)
    assert ours.max() == o3d.max()
    assert ((ours < 0) == (o3d < 0)).all()  # noise is noise in both
    tree = cKDTree(X)
    nbrs = tree.query_ball_point(X, np.nextafter(eps, 0))  # strictly closer than eps
    core = np.array([len(nb) >= m for nb in nbrs])
    assert (ours[core] == o3d[core]).all()  # the clusters themselves, numbered alike
    for i in np.flatnonzero(ours != o3d):  # a border point two clusters reach: either may have it
        near = {int(ours[j]) for j in nbrs[i] if core[j]}
        assert not core[i] and len(near) >= 2 and {int(ours[i]), int(o3d[i])} <= near


def test_grid_dbscan_edges():
    from batloc.acquisition._dbscan import grid_dbscan

    assert grid_dbscan(np.zeros((0, 3)), 1.0, 3).shape == (0,)
    two = np.array([[0.0, 0, 0], [0.5, 0, 0], [10.0, 0, 0]])
    assert grid_dbscan(two, 1.0, 2).tolist() == [0, 0, -1]
    assert grid_dbscan(two, 1.0, 1).tolist() == [0, 0, 1]  # min_points 1: every point is a cluster's core
    with pytest.raises(ValueError, match="eps"):
        grid_dbscan(two, 0.0, 2)
