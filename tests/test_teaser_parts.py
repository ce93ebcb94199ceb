"""TEASER++ building blocks: max clique (vs igraph), cores, adaptive voting (vs brute force), GNC-TLS."""
from __future__ import annotations

import numpy as np
import pytest

from batloc.registration._bits import n_words
from batloc.registration._gnc import gnc_tls_rotation
from batloc.registration._maxclique import core_numbers, is_clique, max_clique
from batloc.registration._voting import adaptive_voting
from batloc.transforms import rotation_about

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
                                       (130, 0.6, 0), (50, 0.85, 0), (300, 0.02, 0)])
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
    R = rotation_about(u, 2.5)
    a = rng.normal(size=(60, 3))
    b = a @ R.T
    b[:30] = rng.normal(size=(30, 3))
    Rest, _, _ = gnc_tls_rotation(a, b, noise_bound=0.01, yaw_axis=u)
    np.testing.assert_allclose(Rest, R, atol=1e-6)


def _cert_case(shared_data, name):
    d = shared_data / "teaser_reference/repo/test/teaser/data" / name
    par = dict(line.split(": ") for line in (d / "parameters.txt").read_text().strip().splitlines())
    v1 = np.loadtxt(d / "v1.csv", delimiter=",").T
    v2 = np.loadtxt(d / "v2.csv", delimiter=",").T
    ld = lambda f: np.loadtxt(d / f, delimiter=",")  # noqa: E731
    return v1, v2, float(par["noise_bound"]), float(par["cbar2"]), ld("R_est.csv"), ld("theta_est.csv"), \
        ld("suboptimality_traj.csv").ravel()


@pytest.mark.parametrize("name", ["certification_small_instances/case_1",
                                  "certification_small_instances/case_2",
                                  "certification_small_instances/case_3",
                                  "certification_large_instances/case_1"])
def test_certifier_certifies_where_the_original_did(shared_data, name):
    from batloc.registration._certify import certify_rotation
    from batloc.transforms import rotation_error_deg

    v1, v2, nb, cbar2, R_est, theta, traj = _cert_case(shared_data, name)
    R, inl, _ = gnc_tls_rotation(v1, v2, nb, cbar2)
    assert rotation_error_deg(R, R_est) < 1e-3                      # same GNC-TLS estimate
    np.testing.assert_array_equal(np.where(inl, 1.0, -1.0), theta)   # same inlier labels
    assert traj[-1] < 1e-9                                           # the original certified it
    c = certify_rotation(v1, v2, R, nb, cbar2, max_iterations=200, tolerance=1e-6)
    assert c.certified and c.suboptimality <= 1e-6
    assert c.iterations <= 3 * len(traj) + 5


def test_certifier_refuses_a_wrong_rotation_and_bounds_a_hard_case(shared_data):
    from batloc.registration._certify import certify_rotation

    v1, v2, nb, cbar2, R_est, theta, traj = _cert_case(shared_data, "certification_small_instances/case_2")
    R_bad = rotation_about(np.array([0.0, 0.0, 1.0]), 0.5) @ R_est
    bad = certify_rotation(v1, v2, R_bad, nb, cbar2, max_iterations=100, tolerance=1e-6)
    assert not bad.certified and bad.suboptimality > 0.05
    v1, v2, nb, cbar2, R_est, theta, traj = _cert_case(shared_data, "certification_large_instances/case_2")
    hard = certify_rotation(v1, v2, R_est, nb, cbar2, max_iterations=60, tolerance=1e-6)
    assert not hard.certified                           # the original: 0.0076 after 1000 iterations
    assert 1e-3 < hard.suboptimality < 10 * traj[59]


def test_column_voting_equals_per_column(rng):
    from batloc.registration._voting import adaptive_voting_columns

    v = np.concatenate([rng.normal([1.0, -2.0, 0.5], 0.003, (40, 3)), rng.uniform(-5, 5, (60, 3))])
    est, inl = adaptive_voting_columns(v, 0.01)
    mask = np.ones(len(v), bool)
    for d in range(3):
        x, ok = adaptive_voting(v[:, d], 0.01)
        assert est[d] == pytest.approx(x)
        mask &= ok
    np.testing.assert_array_equal(inl, mask)


def test_a_step_budget_stops_the_clique_search_at_the_same_clique_whatever_the_clock():
    from batloc.registration._maxclique import max_clique

    rng = np.random.default_rng(7)
    n = 400
    A = rng.random((n, n)) < 0.5
    A = np.triu(A, 1)
    A = A | A.T
    adj = np.zeros((n, (n + 63) // 64), np.uint64)
    for i, j in zip(*np.nonzero(A)):
        adj[i, j >> 6] |= np.uint64(1) << np.uint64(j & 63)
    full = max_clique(adj, exact=True, time_limit_s=60.0)
    assert full.optimal and full.steps > 50
    cut = [max_clique(adj, exact=True, time_limit_s=60.0, max_steps=full.steps // 10) for _ in range(3)]
    assert all(c.timed_out and not c.optimal and c.steps == full.steps // 10 + 1 for c in cut)
    assert all(np.array_equal(c.vertices, cut[0].vertices) for c in cut)
def test_weighted_procrustes_equals_svd_solution(rng):
    """The GNC rotation step (Horn's quaternion, Jacobi) gives the SVD's optimum on SO(3),
    reflections corrected, for noisy and weighted TIMs."""
    from batloc.registration._gnc import _procrustes

    worst = 0.0
    for t in range(300):
        k = int(rng.integers(3, 40))
        a = rng.normal(size=(k, 3))
        b = a @ random_rotation(rng).T + rng.normal(size=(k, 3)) * [0.0, 0.01, 0.5, 5.0][t % 4]
        w = rng.random(k) * (rng.random(k) > 0.3)
        H = (a * w[:, None]).T @ b
        U, S, Vt = np.linalg.svd(H)
        if S[1] < 1e-3 * S[0]:
            continue  # (near) rank one: the optimum is not unique
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        worst = max(worst, float(np.abs(_procrustes(a, b, w) - Vt.T @ D @ U.T).max()))
    assert worst < 1e-9
