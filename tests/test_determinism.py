"""Same input and seed, same output bit for bit (on the same machine)."""
import numpy as np

from batloc.pipeline import localize
from batloc.reference import ReferenceConfig, build_reference
from batloc.sim import small_case


def test_localize_is_deterministic():
    case = small_case(seed=11, kind="prismatic", stride=6)
    ref = build_reference(case.reference_mesh, ReferenceConfig(spacing_mm=3.0))
    a = localize(ref, case.points, views=case.views, calibration=case.calibration)
    b = localize(ref, case.points, views=case.views, calibration=case.calibration)
    assert np.array_equal(a.points.camera, b.points.camera)
    assert np.array_equal(a.points.sigma_mm, b.points.sigma_mm)
    assert np.array_equal(a.reference_to_camera, b.reference_to_camera)
    assert a.status == b.status and a.reasons == b.reasons


def test_twin_is_deterministic():
    a, b = small_case(seed=4, stride=8), small_case(seed=4, stride=8)
    assert np.array_equal(a.scan.points, b.scan.points)
    assert np.array_equal(a.truth.robot, b.truth.robot)
