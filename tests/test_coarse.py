"""The coarse stage end to end on a synthetic module (terminals on +y make it near-symmetric)."""
from __future__ import annotations

import numpy as np
import pytest

from batloc.errors import InputError
from batloc.io import Cloud
from batloc.registration.coarse import CoarseConfig, coarse_register
from batloc.transforms import rotation_error_deg, translation_error

from _module_fixture import scene


@pytest.mark.parametrize("yaw", [17.0, 200.0])
def test_upright_module_is_registered(yaw):
    rng = np.random.default_rng(int(yaw))
    ref, scan, T, up = scene(rng, yaw_deg=yaw, n_ref=40000, n_scan=60000)
    # the resting orientation known (reference +z up): the search is yaw + tilt under it
    r = coarse_register(Cloud(ref), Cloud(scan), CoarseConfig(), up_camera=up,
                        placements=[(np.array([0.0, 0.0, 1.0]), np.ones(len(ref), bool))])
    assert r.valid
    assert rotation_error_deg(r.reference_to_camera, T) < 1.0
    assert translation_error(r.reference_to_camera, T) < 1.0
    assert r.flip_margin > 0.1 and r.fitness > 0.5
    assert r.n_inliers >= 10 and 0 < r.inlier_ratio <= 1
    assert set(r.timings) == {"features", "matching", "teaser", "refine", "total"}


def test_full_so3_search_without_up_axis():
    rng = np.random.default_rng(5)
    ref, scan, T, _ = scene(rng, yaw_deg=120.0, n_ref=40000, n_scan=60000)
    r = coarse_register(Cloud(ref), Cloud(scan), CoarseConfig(restrict_upright=False))
    assert rotation_error_deg(r.reference_to_camera, T) < 1.0
    assert translation_error(r.reference_to_camera, T) < 1.0


def test_symmetric_box_is_flagged_ambiguous():
    """A plain box (no terminals): its 180-degree turn fits as well, so the margin is ~0."""
    import open3d as o3d

    from _module_fixture import sample, upright_pose

    rng = np.random.default_rng(11)
    box = o3d.geometry.TriangleMesh.create_box(300, 100, 144).translate((-150, -50, 0))
    ref = sample(box, 30000, 1, False, 0.0, rng)
    scan = sample(box, 40000, 2, True, 0.1, rng)

    T, o2c = upright_pose(rng, 30.0)
    r = coarse_register(Cloud(ref), Cloud(scan @ T[:3, :3].T + T[:3, 3]), CoarseConfig(),
                        up_camera=o2c[:3, 2])
    assert r.flip_margin < 0.05            # ambiguous: a gate can refuse it


def test_bad_up_axis():
    rng = np.random.default_rng(1)
    ref, scan, T, up = scene(rng, n_ref=20000, n_scan=20000)
    with pytest.raises(InputError):
        coarse_register(Cloud(ref), Cloud(scan), up_camera=[0.0, 0.0, 0.0])


@pytest.mark.parametrize("seed,kind", [(1, "prismatic")])
def test_twin_module_undeformed(seed, kind):
    """The digital twin (batloc.sim) with zero deformation: the rigid truth is exact."""
    from batloc.reference import ReferenceConfig, build_reference
    from batloc.sim import small_case

    case = small_case(seed, kind=kind, thickness_tolerance=0.0, bulge_mm=(0.0, 0.0))
    ref = build_reference(case.reference_mesh, ReferenceConfig(spacing_mm=3.0), cache_dir=None)
    o2c = case.calibration.object_to_camera
    T = o2c @ case.reference_to_object
    # searched over every resting orientation: right, or flagged ambiguous (this prismatic module is
    # nearly symmetric upside down: only 2 mm busbar steps tell, below the coarse voxel)
    found = coarse_register(ref, case.scan, CoarseConfig(), up_camera=o2c[:3, 2])
    assert rotation_error_deg(found.reference_to_camera, T) < 1.0 or found.flip_margin < 0.05
    # with the resting orientation known (the reference's +z up), the pose is exact
    k = int(np.argmax([c.up @ [0.0, 0.0, 1.0] for c in ref.candidates]))
    up_only = [(ref.candidates[k].up, ref.visible[k])]
    r = coarse_register(ref, case.scan, CoarseConfig(), up_camera=o2c[:3, 2], placements=up_only)
    assert rotation_error_deg(r.reference_to_camera, T) < 1.0
    assert translation_error(r.reference_to_camera, T) < 1.0
    assert r.fitness > 0.6 and r.flip_margin > 0.05
    # precomputed reference features give the same result
    from batloc.registration.features import compute_features

    f_ref = compute_features(ref, CoarseConfig().features)
    r2 = coarse_register(ref, case.scan, CoarseConfig(), up_camera=o2c[:3, 2], reference_features=f_ref,
                         placements=up_only)
    np.testing.assert_allclose(r2.reference_to_camera, r.reference_to_camera, atol=1e-9)


@pytest.mark.parametrize("s_a,s_b,decided", [
    (0.957, 0.864, True),   # held-out 7373/1: a stack turned end for end explains most of a large difference
    (0.935, 0.837, True),   # 7373/70, the closest such case measured (2.5 times as many unexplained)
    (0.80, 0.45, True),     # a plain margin of 0.35
    (0.80, 0.60, False),    # neither sure nor far apart
    (0.95, 0.93, False),    # both explain their own: a module that looks the same turned
    (0.864, 0.957, False),
    (float("nan"), 0.1, False),
])
def test_a_pair_of_poses_is_decided_by_a_margin_or_by_how_much_each_leaves_unexplained(s_a, s_b, decided):
    from batloc.registration.coarse import CoarseConfig
    from batloc.registration.decide import pair_decided

    assert pair_decided(s_a, s_b, CoarseConfig()) is decided


def test_a_small_difference_set_decides_by_the_margin_alone_and_a_tiny_one_not_at_all():
    """The ratio test needs many telling points on both poses: on 81 + 115 of them (an 11-cell
    prismatic module that looks the same upside down) 11 unexplained points against 5 are noise."""
    from batloc.registration.coarse import CoarseConfig
    from batloc.registration.decide import pair_decided

    c = CoarseConfig()
    assert pair_decided(0.957, 0.864, c, 27000, 26000)       # the ratio on a large set
    assert not pair_decided(0.957, 0.864, c, 115, 81)        # the same fractions on a small one
    assert pair_decided(0.95, 0.20, c, 500, 400)             # a margin of 0.75 still decides it
    assert not pair_decided(0.95, 0.20, c, 5000, c.deformed_min_telling - 1)  # too few on one pose
    assert not pair_decided(0.864, 0.957, c, 27000, 26000)   # never for the pose that explains less


@pytest.mark.slow
def test_the_winners_own_end_for_end_turn_is_scored():
    # held-out campaign case 2468/910: a horizontal prismatic stack, no fixture, CAD in a random
    # frame, the up direction found. The refined slots went to the other resting face's turned
    # poses; the winner's own turn about the up axis (the truth, pre-scoring fourth) was never
    # refined, and the module was placed 180 degrees off with 24 points ok (87-202 mm off)
    from batloc.campaign import draw_case, run_case

    spec = draw_case(2468, 910, design_fraction=0.0)
    assert (spec.kind, spec.orientation, spec.fixture, spec.export_frame) == \
        ("prismatic", "horizontal", "none", "random")
    rec = run_case(spec, up_given=False)
    assert rec["verdict"] in ("correct", "partial", "rejected")
    assert rec["n_ok"] == 0 or rec["max_ok_error_mm"] < 2.0
