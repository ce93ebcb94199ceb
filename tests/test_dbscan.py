"""The grid DBSCAN (batloc.acquisition._dbscan) against Open3D's ``cluster_dbscan``: the same
labels on seeded clouds of blobs, surfaces and noise, border points that two clusters reach
included (each goes to the lowest-numbered cluster, as Open3D's expansion gives it)."""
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


def _compare(seed: int) -> int:
    """Both on seed's cloud, asserted equal; returns how many border points two clusters reach."""
    from batloc.acquisition._cluster import dbscan
    from batloc.acquisition._dbscan import grid_dbscan

    rng = np.random.default_rng(seed)
    X = _cloud(rng)
    eps, m = float(rng.uniform(1.0, 6.0)), int(rng.integers(2, 12))
    ours, o3d = grid_dbscan(X, eps, m), dbscan(X, eps, m)
    nbrs = cKDTree(X).query_ball_point(X, np.nextafter(eps, 0))  # strictly closer than eps
    core = np.array([len(nb) >= m for nb in nbrs])
    contested = [i for i in np.flatnonzero(~core) if len({int(o3d[j]) for j in nbrs[i] if core[j]}) > 1]
    assert ours.max() == o3d.max() > 0 and (ours == o3d).all(), (len(contested), int((ours != o3d).sum()))
    return len(contested)


@pytest.mark.parametrize("seed", range(12))
def test_grid_dbscan_gives_open3d_labels(seed):
    _compare(seed)


def test_grid_dbscan_contested_border_points_are_tested():
    """The seeded clouds do hold border points that two clusters reach (where a nearest-core rule
    would differ from Open3D's)."""
    assert sum(_compare(s) for s in range(12)) > 0


def test_grid_dbscan_edges():
    from batloc.acquisition._dbscan import grid_dbscan

    assert grid_dbscan(np.zeros((0, 3)), 1.0, 3).shape == (0,)
    two = np.array([[0.0, 0, 0], [0.5, 0, 0], [10.0, 0, 0]])
    assert grid_dbscan(two, 1.0, 2).tolist() == [0, 0, -1]
    assert grid_dbscan(two, 1.0, 1).tolist() == [0, 0, 1]  # min_points 1: every point is a cluster's core
    with pytest.raises(ValueError, match="eps"):
        grid_dbscan(two, 0.0, 2)
