"""The fine stage's corrections (along the stack, no sideways sliding) on a whole twin case:
a prismatic module whose housing hides the cells, where BCPD alone leaves points ~2 mm off."""
import numpy as np
import pytest
from _upright import upright

from batloc.evaluate import Truth, point_errors
from batloc.pipeline import localize
from batloc.reference import build_reference
from batloc.sim import small_case


@pytest.fixture(scope="module")
def prismatic():
    case = small_case(seed=11, kind="prismatic", stride=6)
    return case, build_reference(case.reference_mesh, upright(spacing_mm=3.0).reference)


def _errors(case, ref, on: bool):
    base = upright(spacing_mm=3.0)
    cfg = base.model_copy(update={"stack": base.stack.model_copy(update={"enabled": on}),
                                  "lateral": base.lateral.model_copy(update={"enabled": on})})
    res = localize(ref, case.points, views=case.views, calibration=case.calibration, config=cfg)
    return res, point_errors(res, Truth(case.truth.ids, {"camera": case.truth.camera}), "camera").errors_mm


def test_corrections_bring_every_point_within_tolerance(prismatic):
    case, ref = prismatic
    _, off = _errors(case, ref, False)
    res, on = _errors(case, ref, True)
    assert off.max() > 1.8                      # BCPD alone: a point at the 2 mm tolerance (1.94 mm)
    assert on.max() < 1.2 and on.max() < 0.6 * off.max()
    assert np.median(on) < 0.7 * np.median(off)
    assert res.quality["stack_correspondences"] > 500
    assert 0.0 <= res.quality["max_sideways_removed_mm"] < 2.0
