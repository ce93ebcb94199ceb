"""The fine stage's compiled kernels against their plain references: the vectorised ``exp``
against numpy's, the grid k-NN search against scipy's KD-tree, and the displacement field's
mean from ``k(P, B) @ (W w)`` against ``Q(P) @ w``."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from batloc.registration._bcpd_jit import EXP_MIN, exp_inplace
from batloc.registration._estep import gauss_affinity, knn
from batloc.registration._gridknn import Grid, grid_knn
from batloc.registration._kernels import gauss_matrix, kernel_matrix, sqdist
from batloc.registration.bcpd import BCPDConfig, bcpd


def test_vectorised_exp_within_one_ulp(rng):
    x = np.concatenate([-rng.random(200_000) * 60.0, rng.random(1000) * 700.0,
                        [0.0, -0.0, -1e-300, EXP_MIN, EXP_MIN + 0.1, -0.34657359, 0.34657359, 1e-9]])
    got = exp_inplace(x.copy())
    ref = np.exp(x)
    ulp = np.abs(got - ref) / np.spacing(ref)
    assert ulp.max() <= 2.0  # measured 1.0
    assert exp_inplace(np.array([EXP_MIN - 1e-9, -745.0, -1e4, -np.inf])).tolist() == [0.0] * 4


def test_gauss_matrix_matches_numpy(rng):
    A, B = rng.normal(size=(700, 3)), rng.normal(size=(90, 3))  # above NUMPY_MAX_PAIRS: the numba path
    ref = np.exp(-0.7 * sqdist(A, B))
    np.testing.assert_allclose(gauss_matrix(A, B, -0.7), ref, rtol=5e-16, atol=0)  # the same argument: 1 ulp
    # the argument scaled another way (a product, not a quotient): its rounding, times |x|
    np.testing.assert_allclose(kernel_matrix(A, B, 1.5, "gauss"), np.exp(-sqdist(A, B) / 4.5), rtol=1e-14)
    np.testing.assert_allclose(gauss_affinity(A, B, 0.3, workers=2), np.exp(-sqdist(A, B) / 0.6), rtol=1e-14)


def _surface(rng, n, scale=(3.0, 1.0, 0.5)):
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True) * scale


@pytest.mark.parametrize("k, radius", [(1, np.inf), (8, 0.1), (24, 2.0), (24, 0.05), (3, 0.0)])
def test_grid_knn_equals_kdtree(rng, k, radius):
    P = _surface(rng, 6000)
    Q = np.vstack([P[:1500] + rng.normal(scale=0.05, size=(1500, 3)),
                   rng.normal(scale=20.0, size=(200, 3))])  # and queries far outside the grid
    d0, i0 = cKDTree(P).query(Q, k=k, distance_upper_bound=radius)
    i1, d1 = grid_knn(Grid.build(P), Q, k, radius, return_distance=True)
    assert np.array_equal(i1, i0.reshape(len(Q), k))
    np.testing.assert_allclose(d1, d0.reshape(len(Q), k), rtol=1e-15)
    for workers in (1, 2):  # BCPD's neighbour lists: the grid search over the E-step's fixed ranges
        assert np.array_equal(knn(Q, P, k, radius, workers), i0.reshape(len(Q), k))


def test_grid_knn_degenerate_sets(rng):
    flat = np.c_[rng.random((500, 2)), np.zeros(500)]  # a plane: zero extent along z
    one = np.array([[1.0, 2.0, 3.0]])
    Q = rng.normal(size=(50, 3))
    for P, k in ((flat, 4), (one, 1), (np.repeat(one, 5, axis=0), 5)):
        d0, i0 = cKDTree(P).query(Q, k=k)
        i1, d1 = grid_knn(Grid.build(P), Q, k, return_distance=True)
        np.testing.assert_allclose(d1, d0.reshape(len(Q), k), rtol=1e-15)
        if len(np.unique(P, axis=0)) == len(P):
            assert np.array_equal(i1, i0.reshape(len(Q), k))


def test_field_mean_without_features(rng):
    """``transform`` without ``return_std`` takes ``k(P, B) @ (W w)``: the same points as the
    features' ``Q(P) @ w`` to rounding."""
    Y = _surface(rng, 3000, (30.0, 20.0, 10.0))
    X = Y * [1.0, 1.0, 1.06] + [0.5, 0.0, 1.0]
    res = bcpd(X, Y, BCPDConfig(nystrom_g=150, gamma=3.0, max_iter=40, normalize="x"))
    P = _surface(rng, 20_000, (31.0, 21.0, 11.0))
    mean = res.deformation.transform(P)
    with_std, _ = res.deformation.transform(P, return_std=True)
    np.testing.assert_allclose(mean, with_std, rtol=0, atol=1e-10)


def test_kd_query_on_the_pool_is_scipys_query():
    """kd_query cuts the queries into ranges run on threads: the answer is one query's, bit for bit."""
    from scipy.spatial import cKDTree

    from batloc._threads import kd_query

    rng = np.random.default_rng(5)
    P = rng.random((20000, 3)) * 100
    Q = rng.random((30000, 3)) * 100
    tree = cKDTree(P)
    for k, dub in ((1, 2.0), (8, 3.0), (1, np.inf)):
        d0, i0 = tree.query(Q, k=k, distance_upper_bound=dub)
        for w in (1, 2, 3):
            d1, i1 = kd_query(tree, Q, k, dub, workers=w)
            assert np.array_equal(i0, i1) and np.array_equal(d0, d1)
    d, i = kd_query(tree, Q[:0], 4, 1.0)
    assert d.shape == (0, 4) and i.shape == (0, 4)


@pytest.mark.parametrize("shape, voxel", [((40000, 3), 0.02), ((40000, 3), 1e-6), ((3000, 2), 0.05)])
def test_downsample_voxel_counts_table_equals_sort(shape, voxel, monkeypatch):
    """BCPD++'s density-weighted downsampling: the compiled voxel keys with a count table draw
    exactly the points the sort-based count draws (a grid too fine for a table, and 2-D data,
    take the sort)."""
    from batloc.registration import _downsample
    from batloc.transforms import grid_keys

    P = np.random.default_rng(3).random(shape) * [1.0, 2.0, 0.5][: shape[1]]
    _, key, _ = grid_keys(np.floor((P - P.min(axis=0)) / voxel).astype(np.int64))
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    assert np.array_equal(_downsample._voxel_counts(P, voxel), counts[inv.ravel()])
    fast = _downsample.downsample_indices(P, 1000, voxel, np.random.default_rng(0))
    monkeypatch.setattr(_downsample, "MAX_TABLE_CELLS_PER_POINT", -1)
    assert np.array_equal(fast, _downsample.downsample_indices(P, 1000, voxel, np.random.default_rng(0)))


def test_warm_up_compiles_the_fine_stages_kernels():
    """pipeline.warm_up runs the deform stage with a stack axis, so the along-stack step's kernel
    and the downsampling's are loaded before the first module (not in its latency)."""
    from batloc.pipeline import warm_up
    from batloc.registration import _downsample, stack

    warm_up()
    assert stack._agreement.signatures and _downsample._voxel_keys_3d.signatures
