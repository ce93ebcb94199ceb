"""TEASER++ building blocks: max clique (vs igraph), cores, adaptive voting (vs brute force), GNC-TLS."""
from __future__ import annotations

import numpy as np
import pytest

from batloc.registration._bits import n_words
from batloc.registration._gnc import gnc_tls_rotation, rotation_about_axis
from batloc.registration._maxclique import core_numbers, is_clique, max_clique
from batloc.registration._voting import adaptive_voting

from _teaser_synth import random_rotation


def _bitset(A: np.ndarray) -> np.ndarray:
    n = len(A)
    adj = np.zeros((n, n_words(n)), dtype=np.uint64)
    i, j = np.nonzero(A)
    np.bitwise_or.at(adj, (i, j >> 6), np.left_shift(np.uint64(1), (j & 63).astype(np.uint64)))
    return adj


def _random_graph(rng, n, p, plant=0):
    A = np.triu(rng.random((n, n)) < p, 1)
    if plant:
        c = rng.choice(n, plant, replace=False)
        A[np.ix_(c, c)] = True
        A = np.triu(A, 1)
    return A | A.T


@pytest.mark.parametrize("n,p,plant", [(40, 0.5, 0), (90, 0.3, 0), (150, 0.1, 12), (200, 0.05, 8),
                                       (130, 0.6, 0), (70, 0.9, 0), (300, 0.02, 0)])
def test_exact_clique_matches_igraph(rng, n, p, plant):
    import igraph as ig

    A = _random_graph(rng, n, p, plant)
    adj = _bitset(A)
    res = max_clique(adj, exact=True, time_limit_s=20)
    G = ig.Graph.Adjacency(A.astype(int).tolist(), mode="undirected")
    assert res.optimal and not res.timed_out
    assert len(res.vertices) == G.clique_number()
    assert is_clique(adj, res.vertices)
    heu = max_clique(adj, exact=False)
    assert is_clique(adj, heu.vertices) and len(heu.vertices) <= len(res.vertices)
    core, order = core_numbers(adj)
    np.testing.assert_array_equal(core, G.coreness())
    assert np.all(np.diff(core[order]) >= 0)


def test_empty_and_edgeless_graphs():
    assert len(max_clique(np.zeros((0, 1), np.uint64)).vertices) == 0
    res = max_clique(np.zeros((5, 1), np.uint64))
    assert len(res.vertices) == 1 and res.optimal


def test_heuristic_can_be_suboptimal_and_exact_fixes_it():
    """Two disjoint graphs: a 6-clique of low-core vertices beside a high-core 'wheel' of
    degree-6 vertices without a 6-clique; greedy follows the core numbers into the wheel."""
    rng = np.random.default_rng(3)
    found = False
    for _ in range(40):
        A = _random_graph(rng, 120, 0.25, plant=0)
        adj = _bitset(A)
        e = max_clique(adj, exact=True)
        h = max_clique(adj, exact=False)
        if len(h.vertices) < len(e.vertices):
            found = True
            assert not h.optimal
            break
    assert found, "no random graph where the greedy heuristic is suboptimal; the two solvers may be the same"


def test_time_limit_is_honoured(rng):
    import time

    A = _random_graph(rng, 900, 0.55)
    adj = _bitset(A)
    t = time.perf_counter()
    res = max_clique(adj, exact=True, time_limit_s=0.2)
    dt = time.perf_counter() - t
    assert res.timed_out and not res.optimal
    assert dt < 1.5
    assert is_clique(adj, res.vertices) and len(res.vertices) >= 8


def _tls_cost(x, v, c, cbar2=1.0):
    return np.minimum((x - v) ** 2 / c ** 2, cbar2).sum()


@pytest.mark.parametrize("seed", range(6))
def test_adaptive_voting_is_globally_optimal(seed):
    rng = np.random.default_rng(seed)
    k = int(rng.integers(5, 60))
    v = np.concatenate([rng.normal(3.0, 0.05, k // 3), rng.uniform(-10, 10, k - k // 3)])
    c = rng.uniform(0.05, 0.5, k)
    x, inl = adaptive_voting(v, c)
    grid = np.linspace(v.min() - 1, v.max() + 1, 100001)
    brute = min(np.minimum((g - v[None]) ** 2 / c[None] ** 2, 1.0).sum(1).min()
                for g in np.array_split(grid[:, None], 20))
    assert _tls_cost(x, v, c) <= brute + 1e-9
    np.testing.assert_array_equal(inl, np.abs(v - x) <= c * (1 + 1e-12))


def test_adaptive_voting_recovers_translation_component(rng):
    v = np.concatenate([0.7 + rng.uniform(-0.01, 0.01, 30), rng.uniform(-3, 3, 70)])
    x, inl = adaptive_voting(v, 0.01)
    assert abs(x - 0.7) < 0.005 and inl[:30].all()


@pytest.mark.parametrize("outlier_rate", [0.0, 0.5, 0.8])
def test_gnc_tls_rotation(rng, outlier_rate):
    R = random_rotation(rng)
    a = rng.normal(size=(200, 3))
    b = a @ R.T + rng.uniform(-0.005, 0.005, (200, 3))
    m = int(outlier_rate * 200)
    b[:m] = rng.normal(size=(m, 3)) * 2
    Rest, inl, _ = gnc_tls_rotation(a, b, noise_bound=0.02)
    from batloc.transforms import rotation_error_deg

    assert rotation_error_deg(Rest, R) < 0.5
    assert inl[m:].all() and (m == 0 or inl[:m].mean() < 0.1)


def test_gnc_yaw_only(rng):
    u = np.array([0.0, -0.6, 0.8])
    R = rotation_about_axis(u, 2.5)
    a = rng.normal(size=(60, 3))
    b = a @ R.T
    b[:30] = rng.normal(size=(30, 3))
    Rest, _, _ = gnc_tls_rotation(a, b, noise_bound=0.01, yaw_axis=u)
    np.testing.assert_allclose(Rest, R, atol=1e-6)
