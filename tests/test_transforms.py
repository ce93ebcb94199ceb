import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from batloc.errors import InputError
from batloc.transforms import (
    Transform,
    check_rigid,
    is_rigid,
    make_transform,
    project_to_so3,
    rot_z,
    rotation_error_deg,
    translation_error,
)

quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: np.linalg.norm(q) > 1e-3)
vecs = st.lists(st.floats(-1e3, 1e3, allow_nan=False), min_size=3, max_size=3)


def _T(q, t, s="a", d="b"):
    return Transform.from_rt(Rotation.from_quat(q).as_matrix(), t, s, d)


@settings(max_examples=60, deadline=None)
@given(quats, vecs, quats, vecs)
def test_compose_inverse_apply(q1, t1, q2, t2):
    A = _T(q1, t1, "a", "b")
    B = _T(q2, t2, "b", "c")
    P = np.array([[1.0, 2.0, 3.0], [-40.0, 5.0, 600.0]])
    AB = B @ A
    assert AB.source == "a" and AB.target == "c"
    np.testing.assert_allclose(AB.apply(P), B.apply(A.apply(P)), atol=1e-8)
    np.testing.assert_allclose((A.inverse() @ A).matrix, np.eye(4), atol=1e-9)
    np.testing.assert_allclose(A.inverse().apply(A.apply(P)), P, atol=1e-8)
    assert is_rigid(AB.matrix)


def test_compose_checks_frames():
    A = Transform(np.eye(4), "reference", "camera")
    with pytest.raises(ValueError, match="frames"):
        A @ A


@settings(max_examples=60, deadline=None)
@given(st.floats(-179, 179), st.floats(-179, 179))
def test_rotation_error_is_geodesic(a, b):
    d = abs(a - b)
    assert rotation_error_deg(rot_z(a), rot_z(b)) == pytest.approx(min(d, 360 - d), abs=1e-5)


def test_translation_error_and_error_to():
    A = Transform.from_rt(np.eye(3), [0, 0, 0])
    B = Transform.from_rt(np.eye(3), [3, 4, 0])
    assert translation_error(A.matrix, B.matrix) == pytest.approx(5.0)
    assert A.error_to(B) == pytest.approx((0.0, 5.0))


def test_check_rigid_rejects_non_rigid():
    M = np.eye(4)
    M[0, 0] = 2.0
    with pytest.raises(InputError, match="not a rigid transform"):
        check_rigid(M, "c.json", "camera_to_robot")
    with pytest.raises(InputError, match="4x4"):
        check_rigid(np.eye(3), "c.json")
    with pytest.raises(InputError, match="NaN"):
        check_rigid(np.full((4, 4), np.nan), "c.json")
    R = -np.eye(4)
    R[3, 3] = 1
    assert not is_rigid(R)  # a reflection


def test_project_to_so3(rng):
    R = Rotation.random(random_state=1).as_matrix()
    Rn = project_to_so3(R + 1e-3 * rng.standard_normal((3, 3)))
    assert is_rigid(np.block([[Rn, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    assert rotation_error_deg(Rn, R) < 0.2


def test_to_frames_follows_the_contract():
    """Step 4 by the contract's formulas: p_obj = inv(object_to_camera) p_cam; at table angle a the
    robot meets the module at camera_to_robot @ object_to_camera @ Rz(a) @ p_obj; normals turn alike."""
    from batloc.pipeline import to_frames
    from batloc.types import Calibration

    rng = np.random.default_rng(4)
    o2c = make_transform(Rotation.from_rotvec([2.0, 0.3, -0.1]).as_matrix(), [20.0, -40.0, 700.0])
    c2r = make_transform(Rotation.from_rotvec([0.2, -0.4, 1.1]).as_matrix(), [400.0, 100.0, 300.0])
    P = rng.normal(size=(5, 3)) * 50.0 + [0.0, 0.0, 650.0]
    N = Rotation.random(5, random_state=1).apply([0.0, 0.0, 1.0])
    out = to_frames(list("abcde"), P, P, np.ones(5), Calibration(c2r, o2c), 30.0, normals_camera=N)
    p_obj = (np.linalg.inv(o2c) @ np.c_[P, np.ones(5)].T).T[:, :3]
    np.testing.assert_allclose(out.object, p_obj, atol=1e-9)
    T = c2r @ o2c @ rot_z(30.0)
    np.testing.assert_allclose(out.robot, (T @ np.c_[p_obj, np.ones(5)].T).T[:, :3], atol=1e-9)
    np.testing.assert_allclose(out.normal_robot, N @ (T @ np.linalg.inv(o2c))[:3, :3].T, atol=1e-12)
    np.testing.assert_allclose(out.normal_object, N @ np.linalg.inv(o2c)[:3, :3].T, atol=1e-12)
    only_robot = to_frames(list("abcde"), P, P, np.ones(5), Calibration(c2r, None))
    assert only_robot.object is None
    np.testing.assert_allclose(only_robot.robot, (c2r @ np.c_[P, np.ones(5)].T).T[:, :3], atol=1e-9)
    with pytest.raises(InputError, match="table-angle"):
        to_frames(list("abcde"), P, P, np.ones(5), Calibration(c2r, None), 30.0)
    none = to_frames(list("abcde"), P, P, np.ones(5), None)
    assert none.object is None and none.robot is None
