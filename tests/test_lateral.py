"""The sideways-sliding correction keeps axial and face-normal motion and removes the rest."""
import numpy as np
import pytest

from batloc.registration.lateral import remove_sideways_sliding
from batloc.transforms import make_transform, rot_z


@pytest.fixture
def model():
    rng = np.random.default_rng(0)
    return rng.uniform([-60, -40, 0], [60, 40, 200], (3000, 3))


def _rigid(T, P):
    return P @ T[:3, :3].T + T[:3, 3]


def test_physical_motion_is_kept_and_sliding_removed(model):
    T = make_transform(rot_z(3.0)[:3, :3], [2.0, -1.0, 0.5])
    axis = np.array([0.0, 0.0, 1.0])
    pts = np.array([[60.0, 0.0, 100.0],    # side face, normal +x
                    [0.0, 0.0, 200.0],     # top face, normal +z
                    [0.0, -40.0, 50.0]])   # side face, normal -y
    normals = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    physical = np.array([[1.5, 0, 3.0], [0, 0, 6.0], [0, -0.8, 1.0]])   # bulge along the normal + axial
    sliding = np.array([[0, 1.2, 0], [2.0, -1.0, 0], [0.7, 0, 0]])      # along the faces, across the axis
    after = _rigid(T, pts + physical + sliding)
    res = remove_sideways_sliding(pts, after, normals, axis, model, _rigid(T, model))
    np.testing.assert_allclose(res.points, _rigid(T, pts + physical), atol=1e-9)
    np.testing.assert_allclose(res.removed_mm, np.linalg.norm(sliding, axis=1), atol=1e-9)
    np.testing.assert_allclose(res.rigid, T, atol=1e-9)


def test_nothing_to_remove_and_sign_free_normals(model):
    axis = np.array([0.0, 0.0, 2.0])
    pts = np.array([[60.0, 0.0, 100.0], [0.0, 0.0, 200.0]])
    after = pts + [[1.0, 0.0, 2.0], [0.0, 0.0, 4.0]]
    for sign in (1.0, -1.0):
        n = sign * np.array([[1.0, 0, 0], [0, 0, 1.0]])
        res = remove_sideways_sliding(pts, after, n, axis, model, model)
        np.testing.assert_allclose(res.points, after, atol=1e-9)
        assert np.all(res.removed_mm < 1e-9)
