"""``batloc.localize(warm_start=)``: what it keeps of a run on fewer views (the service's streaming
mode; its end-to-end agreement with the exact mode is tests/test_service.py's)."""
from __future__ import annotations

import numpy as np


def test_warm_start_kept_only_for_the_same_inputs_and_a_pose_that_still_fits():
    """``localize(warm_start=)`` keeps the earlier pose and fit only for the same reference
    model, points and configuration, and only while the pose fits the new scan no worse."""
    from types import SimpleNamespace

    from scipy.spatial import cKDTree

    from batloc.config import get_preset
    from batloc.pipeline import _warm_prior
    from batloc.types import SupportPoints

    rng = np.random.default_rng(0)
    P = rng.uniform(-50, 50, (3000, 3))
    cfg = get_preset("B")
    model = object()
    points = SupportPoints(("a", "b"), np.zeros((2, 3)))
    fitted = SimpleNamespace(fit=object(), focus=None, pose=SimpleNamespace(ref_cam=P))
    extras = {"fitted": fitted, "coarse": "C", "reference_model": model, "point_ids": ("a", "b"), "n_views": 7,
              "rigid_fitness": 1.0}
    prior = SimpleNamespace(extras=extras, parameters=cfg.model_dump(mode="json"))
    same = SimpleNamespace(tree=cKDTree(P))
    kept, info = _warm_prior(prior, model, points, same, cfg)
    assert kept == ("C", fitted.pose, fitted) and info["kept"] and info["rigid_fitness"] == 1.0
    assert _warm_prior(None, model, points, same, cfg) == (None, None)
    other_cfg = get_preset("A")
    one_point = SupportPoints(("a",), np.zeros((1, 3)))
    for args in ((prior, object(), points, same, cfg), (prior, model, one_point, same, cfg),
                 (prior, model, points, same, other_cfg)):
        kept, info = _warm_prior(*args)
        assert kept is None and not info["kept"] and "same" in info["why_not"]
    moved = SimpleNamespace(tree=cKDTree(P + [0.0, 0.0, 5.0]))  # the new scan says the pose is wrong
    kept, info = _warm_prior(prior, model, points, moved, cfg)
    assert kept is None and info["rigid_fitness"] < 0.9 and "worse" in info["why_not"]


def test_warm_fitness_is_computed_once_when_asked_for():
    """A result's ``rigid_fitness`` (what a later warm start compares with) is computed when first
    asked for and kept: the service asks during the speculation, a one-shot run never does."""
    from types import SimpleNamespace

    from batloc.pipeline import _rigid_fitness, warm_fitness

    calls = []

    def fitness():
        calls.append(1)
        return 0.75

    import functools

    res = SimpleNamespace(extras={"rigid_fitness": functools.cache(fitness)})
    assert warm_fitness(res) == 0.75 and warm_fitness(res) == 0.75 and len(calls) == 1
    assert warm_fitness(SimpleNamespace(extras={"rigid_fitness": 0.5})) == 0.5  # a plain value passes
    assert callable(_rigid_fitness)
