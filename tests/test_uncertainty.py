import numpy as np
import pytest

from batloc.uncertainty import UncertaintyConfig, calibrated_sigma


@pytest.mark.parametrize("cfg", [UncertaintyConfig(), UncertaintyConfig(floor_mm=0.3, visibility_mm=2.0)])
def test_sigma_never_undercuts_the_posterior_nor_the_floor(cfg):
    post = np.array([0.05, 0.05, 0.05, 2.0])
    seen = np.array([100, 10, 0, 100])
    s = calibrated_sigma(post, seen, cfg)
    assert np.all(s >= cfg.posterior_scale * post)
    assert np.all(s >= cfg.floor_mm)
    assert np.isclose(s[2], np.sqrt(0.05 ** 2 + cfg.floor_mm ** 2 + cfg.visibility_mm ** 2))


def test_visibility_term_grows_where_the_scan_saw_little():
    cfg = UncertaintyConfig(floor_mm=0.3, visibility_mm=2.0)
    s = calibrated_sigma(np.full(3, 0.05), np.array([100, 10, 0]), cfg)
    assert s[0] < s[1] < s[2]


def _box(n=40, seed=0):
    """A 200 x 100 x 80 mm box lying with its stack axis along x, up along z: its top face, its
    two long side faces (normals +-y) and its end plates (normals +-x); points and outward normals."""
    rng = np.random.default_rng(seed)
    u, v = rng.uniform(size=(2, n * n))
    faces = [
        (np.c_[200 * u, 100 * v, np.full_like(u, 80.0)], (0, 0, 1)),
        (np.c_[200 * u, np.zeros_like(u), 80 * v], (0, -1, 0)),
        (np.c_[200 * u, np.full_like(u, 100.0), 80 * v], (0, 1, 0)),
        (np.c_[np.zeros_like(u), 100 * u, 80 * v], (-1, 0, 0)),
    ]
    P = np.vstack([f for f, _ in faces])
    N = np.vstack([np.tile(nrm, (len(f), 1)) for f, nrm in faces]).astype(float)
    return P, N


def test_vertical_gap_is_what_the_top_face_moved_that_the_side_faces_did_not():
    from batloc.quality import vertical_gap

    P, N = _box()
    up, axis = np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])
    F = P.copy()
    F[N[:, 2] > 0.5, 2] -= 1.4   # the fit moved the top face down 1.4 mm and left the sides
    F[:, 0] += 0.3 * P[:, 0] / 200  # and grew the stack: along the axis, no part of the gap
    g = vertical_gap(P, N, F, up, axis)
    assert g is not None
    assert np.allclose(g.direction, up) and g.gap_mm == pytest.approx(1.4, abs=1e-9)
    # a side face carries it all, the top face nothing, a face at 45 degrees 1/sqrt(2) of it
    side, top, slant = g.term(np.array([[0, 1.0, 0], [0, 0, 1.0], [0, -0.5 ** 0.5, 0.5 ** 0.5]]), 3)
    assert side == pytest.approx(1.4) and top == pytest.approx(0.0) and slant == pytest.approx(1.4 * 0.5 ** 0.5)
    # the whole module moved up rigidly: both faces alike, no gap
    G = P + [0.0, 0.0, 2.0]
    assert vertical_gap(P, N, G, up, axis).gap_mm == pytest.approx(0.0, abs=1e-9)


def test_a_vertical_stack_has_no_vertical_gap():
    # the along-stack step pins a stack standing on its end plate in the up direction
    from batloc.quality import vertical_gap

    P, N = _box()
    F = P.copy()
    F[N[:, 2] > 0.5, 2] -= 1.4
    assert vertical_gap(P, N, F, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0])) is None
    # a stack tilted 30 degrees from vertical carries only the part of up across its axis
    axis = np.array([np.sin(np.pi / 6), 0.0, np.cos(np.pi / 6)])
    g = vertical_gap(P, N, F, np.array([0.0, 0.0, 1.0]), axis)
    assert g is None or g.gap_mm < 1.4
