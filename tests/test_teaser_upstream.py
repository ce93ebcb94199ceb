"""Ours must not repeat what the original TEASER++ (f91cfdb) got wrong (teaser_reference/README.txt):
settings silently ignored, unsafe solver reuse, off-by-one k-core heuristic ids."""
from __future__ import annotations

import time

import numpy as np
import pytest

from batloc.registration._maxclique import is_clique
from batloc.registration._tims import consistency_graph
from batloc.registration.teaser import TeaserConfig, teaser_register

from _teaser_synth import bunny_mesh, problem, surface_points


@pytest.fixture(scope="module")
def bunny30(shared_data):
    """N = 1000 at 30 % outliers: the case where upstream's KCORE_HEU returned shifted ids."""
    rng = np.random.default_rng(100030)
    src = surface_points(bunny_mesh(shared_data), 1000, rng)
    return problem(src, 0.30, rng)


def test_heuristic_ids_are_the_inliers_not_shifted(bunny30):
    src, dst, R, t, mask = bunny30
    r = teaser_register(src, dst, TeaserConfig(noise_bound=0.01, clique="heuristic"))
    assert r.config.clique == "heuristic"
    assert r.max_clique_size >= 0.99 * mask.sum()
    assert mask[r.max_clique].all()                      # upstream: only 69.5 % were inliers
    assert is_clique(consistency_graph(src, dst, 0.02), r.max_clique)
    assert mask[r.inliers].all() and len(r.inliers) >= 0.98 * mask.sum()


def test_settings_are_honoured_not_defaults(bunny30, rng):
    src, dst, *_ = bunny30
    chain = teaser_register(src, dst, TeaserConfig(noise_bound=0.01, rotation_tim_graph="chain"))
    comp = teaser_register(src[:200], dst[:200], TeaserConfig(noise_bound=0.01,
                                                               rotation_tim_graph="complete"))
    k = comp.max_clique_size
    assert chain.n_rotation_tims == chain.max_clique_size
    assert comp.n_rotation_tims == k * (k - 1) // 2
    # the time limit is obeyed: a hard instance (a huge noise bound makes a dense random graph)
    a = rng.normal(size=(1500, 3))
    b = rng.normal(size=(1500, 3))
    cfg = TeaserConfig(noise_bound=0.35, clique="exact", clique_time_limit_s=0.1)
    t0 = time.perf_counter()
    r = teaser_register(a, b, cfg)
    assert time.perf_counter() - t0 < 2.0
    assert r.clique_timed_out and not r.clique_optimal
    assert r.config == cfg and r.config.clique_time_limit_s == 0.1
    # noise_bound and estimate_scaling really change the outcome
    tight = teaser_register(src, dst, TeaserConfig(noise_bound=0.002))
    assert tight.max_clique_size < 0.5 * chain.max_clique_size
    scaled = teaser_register(src[:300], 2.0 * dst[:300], TeaserConfig(noise_bound=0.02, estimate_scaling=True))
    assert abs(scaled.scale - 2.0) < 0.02


def test_repeated_calls_are_independent(bunny30, shared_data):
    """No solver state: calling on problem A, then B, then A gives A's first result again
    (upstream multiplied the rotation noise bound by 2/s on every solve and kept the graph)."""
    src, dst, *_ = bunny30
    rng = np.random.default_rng(7)
    other = problem(surface_points(bunny_mesh(shared_data), 500, rng), 0.9, rng)
    cfg = TeaserConfig(noise_bound=0.01, estimate_scaling=True)
    first = teaser_register(src[:400], dst[:400], cfg)
    teaser_register(other[0], other[1], cfg)
    teaser_register(other[0], 3.0 * other[1], cfg)
    again = teaser_register(src[:400], dst[:400], cfg)
    np.testing.assert_array_equal(first.transform, again.transform)
    np.testing.assert_array_equal(first.inliers, again.inliers)
    np.testing.assert_array_equal(first.max_clique, again.max_clique)
    assert cfg == TeaserConfig(noise_bound=0.01, estimate_scaling=True)   # config not mutated
    with pytest.raises(Exception):
        cfg.noise_bound = 1.0  # frozen


def test_unknown_or_invalid_settings_are_refused_not_ignored():
    from pydantic import ValidationError

    with pytest.raises(ValidationError):
        TeaserConfig(inlier_selection_mode="PMC_HEU")          # not a setting of ours: refused
    with pytest.raises(ValidationError):
        TeaserConfig(clique="kcore")
    with pytest.raises(ValidationError):
        TeaserConfig(noise_bound=0.0)
