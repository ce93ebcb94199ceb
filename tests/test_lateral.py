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


def _stack_model(rng):
    """A box stack along z: cell faces across the stack at z = 0, 25, ..., 200 (normals +-z) and
    side faces (normals +-x); model points and their normals."""
    faces = []
    for z in np.arange(0.0, 201.0, 25.0):
        P = np.c_[rng.uniform(-60, 60, 300), rng.uniform(-40, 40, 300), np.full(300, z)]
        faces.append((P, np.tile([0.0, 0.0, 1.0], (300, 1))))
    for x in (-60.0, 60.0):
        P = np.c_[np.full(1500, x), rng.uniform(-40, 40, 1500), rng.uniform(0, 200, 1500)]
        faces.append((P, np.tile([np.sign(x), 0.0, 0.0], (1500, 1))))
    return np.concatenate([f[0] for f in faces]), np.concatenate([f[1] for f in faces])


def test_along_stack_motion_is_the_cross_sections_not_a_shear():
    """A flat side face has nothing that pins it along the stack: a smooth field may shear it
    (here 1.5 mm more at the side than the cross-section moved). With the model's normals given,
    each support point takes its cross-section's along-stack motion, measured where faces across
    the stack show it: between two cell faces, interpolated; a cross-section may tilt."""
    rng = np.random.default_rng(3)
    M, N = _stack_model(rng)
    axis = np.array([0.0, 0.0, 1.0])

    def growth(P):  # each cell thickens by its own factor, the stack tilts a little (0.2 degrees)
        return 0.04 * P[:, 2] + 0.01 * np.maximum(P[:, 2] - 100.0, 0.0) + np.tan(np.radians(0.2)) * P[:, 1]

    M_after = M + np.outer(growth(M), axis)
    pts = np.array([[60.0, 0.0, 110.0], [60.0, 30.0, 40.0], [-60.0, -20.0, 180.0]])  # on the side faces
    normals = np.array([[1.0, 0, 0], [1.0, 0, 0], [-1.0, 0, 0]])
    true_after = pts + np.outer(growth(pts), axis)
    sheared = true_after + np.outer([1.5, -1.0, 1.2], axis)  # what the field gave
    plain = remove_sideways_sliding(pts, sheared, normals, axis, M, M_after)
    assert np.abs(plain.points - true_after).max() > 0.9  # the shear stays without the normals
    res = remove_sideways_sliding(pts, sheared, normals, axis, M, M_after, model_normals=N)
    np.testing.assert_allclose(res.points, true_after, atol=0.1)  # (the rigid fit takes up a little of the tilt)


def test_a_lattice_keeps_motion_along_both_directions(model):
    """Cells in a holder (rows along z, columns along x): a column's motion along x is physical
    and kept; sliding along y inside a face whose normal is +z (a strip's edge) is still removed."""
    T = make_transform(np.eye(3), [1.0, 0.5, -0.5])  # (a turn about z would turn the x direction)
    axes = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    pts = np.array([[20.0, 40.0, 100.0],    # a weld on a cap, normal +y
                    [-30.0, 0.0, 200.0]])   # top face, normal +z
    normals = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    physical = np.array([[1.1, 0.3, 2.0], [-0.9, 0.0, 5.0]])   # along x and z, the cap's seating along y
    sliding = np.array([[0.0, 0.0, 0.0], [0.0, 1.4, 0.0]])     # along the top face, across both
    after = _rigid(T, pts + physical + sliding)
    res = remove_sideways_sliding(pts, after, normals, axes, model, _rigid(T, model))
    np.testing.assert_allclose(res.points, _rigid(T, pts + physical), atol=1e-9)
    np.testing.assert_allclose(res.removed_mm, np.linalg.norm(sliding, axis=1), atol=1e-9)
    # with the stack axis alone, the column's motion along x is removed as sliding
    single = remove_sideways_sliding(pts, after, normals, axes[0], model, _rigid(T, model))
    assert single.removed_mm[0] > 1.0
