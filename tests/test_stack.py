"""The along-stack refinement recovers a per-cell shift from the faces that show it."""
import numpy as np
import pytest

from batloc.registration.stack import StackConfig, refine_along_stack

N_CELLS, PITCH, GAP = 8, 27.0, 3.0


def _stack(rng, with_rings=True, n=40000):
    """Points and normals of a stack of boxes (60 x 100 mm, 24 mm thick, 3 mm gaps): the side
    faces (normals across z) and, with ``with_rings``, a 5 mm ring of each box's top and bottom
    faces (normals along z: what grooves between cells show)."""
    P, Nm = [], []
    for i in range(N_CELLS):
        z0, z1 = i * PITCH, i * PITCH + PITCH - GAP
        m = n // (2 * N_CELLS)
        # side faces x = +-30 and y = +-50
        side = rng.integers(0, 4, m)
        u = rng.uniform(-1, 1, m)
        z = rng.uniform(z0, z1, m)
        p = np.zeros((m, 3))
        nn = np.zeros((m, 3))
        sx = side < 2
        sg = np.where(side % 2 == 0, 1.0, -1.0)
        p[sx, 0], p[sx, 1] = 30 * sg[sx], 50 * u[sx]
        p[~sx, 0], p[~sx, 1] = 30 * u[~sx], 50 * sg[~sx]
        nn[sx, 0], nn[~sx, 1] = sg[sx], sg[~sx]
        p[:, 2] = z
        P.append(p)
        Nm.append(nn)
        if with_rings:
            r = rng.uniform(-1, 1, (m, 2)) * [30, 50]
            inner = (np.abs(r[:, 0]) < 25) & (np.abs(r[:, 1]) < 45)
            r = r[~inner]
            top = rng.random(len(r)) < 0.5
            p = np.c_[r, np.where(top, z1, z0)]
            P.append(p)
            Nm.append(np.c_[np.zeros((len(r), 2)), np.where(top, 1.0, -1.0)])
    return np.vstack(P), np.vstack(Nm)


def _true_shift(z, scales):
    """Shift along z of a stack whose cell i is scaled by scales[i] about its bottom (a random walk)."""
    knots = np.arange(N_CELLS + 1) * PITCH
    cum = np.r_[0.0, np.cumsum((scales - 1) * (PITCH - GAP))]
    return np.interp(z, knots, cum)


@pytest.fixture
def scene():
    rng = np.random.default_rng(3)
    model, normals = _stack(rng)
    scales = 1 + rng.uniform(-0.12, 0.12, N_CELLS)
    scan_src, scan_n = _stack(rng)
    scan = scan_src + _true_shift(scan_src[:, 2], scales)[:, None] * [0, 0, 1]
    scan += rng.normal(0, 0.05, scan.shape)
    zq = (np.arange(N_CELLS) + 0.5) * PITCH - GAP / 2
    query = np.c_[np.full(N_CELLS, 30.0), np.zeros(N_CELLS), zq]
    return model, normals, scan, scan_n, query, _true_shift(zq, scales)


def test_recovers_per_cell_shift(scene):
    model, normals, scan, scan_n, query, truth = scene
    assert np.max(np.abs(truth)) > 2.0  # the walk is worth correcting
    res = refine_along_stack(model, normals, scan, scan_n, [0, 0, 1], query)
    err = np.abs(res.query_shift - truth)
    assert np.max(err) < 0.35, err
    assert res.n_correspondences > 1000
    # the shifted query points are the query moved along the axis only
    moved = res.apply(query)
    np.testing.assert_allclose(moved[:, :2], query[:, :2])
    np.testing.assert_allclose(moved[:, 2] - query[:, 2], res.query_shift, atol=1e-9)


def test_axis_sign_and_length_do_not_matter(scene):
    model, normals, scan, scan_n, query, truth = scene
    a = refine_along_stack(model, normals, scan, scan_n, [0, 0, 1], query)
    b = refine_along_stack(model, normals, scan, scan_n, [0, 0, -2.0], query)
    np.testing.assert_allclose(a.apply(query), b.apply(query), atol=0.05)  # knot grids differ


def test_no_information_keeps_estimate_and_says_so():
    rng = np.random.default_rng(4)
    model, normals = _stack(rng, with_rings=False)
    scan, scan_n = _stack(rng, with_rings=False)
    scan = scan + [0, 0, 2.0]
    query = np.array([[30.0, 0.0, 100.0]])
    cfg = StackConfig()
    res = refine_along_stack(model, normals, scan, scan_n, [0, 0, 1], query, cfg)
    assert res.n_correspondences == 0
    assert abs(res.query_shift[0]) < 1e-9
    assert res.query_std[0] > 0.5 * cfg.prior_mm  # the prior alone (its curvature term correlates knots)


def test_information_lowers_the_posterior(scene):
    model, normals, scan, scan_n, query, _ = scene
    res = refine_along_stack(model, normals, scan, scan_n, [0, 0, 1], query)
    assert np.all(res.query_std < 0.5 * StackConfig().prior_mm)


def test_misfit_flags_sections_that_do_not_move_as_one(scene):
    model, normals, scan, scan_n, query, _ = scene
    consistent = refine_along_stack(model, normals, scan, scan_n, [0, 0, 1], query)
    torn = scan.copy()
    torn[torn[:, 0] > 0, 2] += 1.5  # one half of every section moves 1.5 mm more than the other
    split = refine_along_stack(model, normals, torn, scan_n, [0, 0, 1], query)
    assert np.all(consistent.query_misfit < 0.25)
    assert np.all(split.query_misfit > 0.5)
    assert np.all(split.query_misfit > 2 * consistent.query_misfit)


def test_a_short_region_fewer_knots_than_the_misfit_window(scene):
    """A focus region (``--only``) can span fewer knots than the misfit's pooling window: it failed
    with an IndexError (``np.convolve(..., "same")`` returned the window's length)."""
    model, normals, scan, scan_n, _, _ = scene
    cfg = StackConfig()
    z_lo, z_hi = 3 * PITCH - 2.0, 3 * PITCH + 2.5  # 4.5 mm of stack: cell 3's bottom face
    keep = (model[:, 2] > z_lo) & (model[:, 2] < z_hi)
    keep_s = (scan[:, 2] > z_lo - 5) & (scan[:, 2] < z_hi + 5)
    q = np.array([[30.0, 0.0, 3 * PITCH]])
    whole = refine_along_stack(model, normals, scan, scan_n, [0, 0, 1], q, cfg)
    res = refine_along_stack(model[keep], normals[keep], scan[keep_s], scan_n[keep_s], [0, 0, 1], q, cfg)
    assert len(res.knots_s) < 2 * cfg.misfit_window + 1 and res.n_correspondences > 100
    assert np.all(np.isfinite(res.query_misfit)) and np.all(np.isfinite(res.query_std))
    assert abs(res.query_shift[0] - whole.query_shift[0]) < 0.3


def test_matching_equals_first_agreeing_of_k_neighbours(rng):
    """_match asks for the nearest scan point first and for k neighbours only where it does not
    agree: the same correspondences as taking the first agreeing of the k nearest everywhere."""
    from scipy.spatial import cKDTree

    from batloc.registration.stack import _match

    X = rng.normal(size=(4000, 3)) * 10
    Xn = rng.normal(size=X.shape)
    Xn /= np.linalg.norm(Xn, axis=1, keepdims=True)
    P = X[rng.choice(len(X), 1500)] + rng.normal(size=(1500, 3))
    Pn = Xn[rng.choice(len(X), 1500)]
    tree = cKDTree(X)
    for signed in (True, False):
        cfg = StackConfig(signed_normals=signed, max_distance_mm=2.5)
        rows, cols = _match(tree, P, Pn, Xn, cfg)
        d, j = tree.query(P, k=cfg.neighbours, distance_upper_bound=cfg.max_distance_mm)
        found = np.isfinite(d)
        jc = np.where(found, j, 0)
        agree = np.einsum("ikd,id->ik", Xn[jc], Pn)
        good = found & ((agree if signed else np.abs(agree)) >= cfg.min_normal_agreement)
        first = np.argmax(good, axis=1)
        ref_rows = np.flatnonzero(good[np.arange(len(P)), first])
        assert 0 < len(ref_rows) < len(P)
        assert np.array_equal(rows, ref_rows)
        assert np.array_equal(cols, jc[ref_rows, first[ref_rows]])


def _fins(rng, xs, n=300, bias=None):
    """Thin plates across x at ``xs`` (both faces, normals +-x), 80 x 40 mm; ``bias``: each plate
    displaced along x by its own amount (a face's systematic error, not a motion)."""
    P, Nm = [], []
    for i, x in enumerate(xs):
        for sg in (-1.0, 1.0):
            b = 0.0 if bias is None else bias[i]
            P.append(np.c_[np.full(n, x + 0.5 * sg + b), rng.uniform(-40, 40, n), rng.uniform(-20, 20, n)])
            Nm.append(np.tile([sg, 0.0, 0.0], (n, 1)))
    return np.vstack(P), np.vstack(Nm)


def test_a_lattice_shift_between_two_far_ends_stays_flat_and_honest():
    # a holder's faces seen only at its two ends (held-out campaign 4711, case 230: the middle
    # of a horizontal holder unseen): with the stack's settings the shift follows the slopes the
    # ends' faces happen to show, 0.5-1.2 mm into the unseen middle; along a lattice direction it
    # stays within the faces' own error and its sigma says so
    xs = np.r_[np.arange(0, 12, 3.0), np.arange(168, 180, 3.0)]
    query = np.c_[np.linspace(20, 160, 15), np.zeros(15), np.zeros(15)]
    free, lattice = [], []
    for seed in range(5):
        rng = np.random.default_rng(seed)
        model, normals = _fins(rng, xs)
        scan, scan_n = _fins(rng, xs, bias=rng.normal(0, 0.1, len(xs)))  # truth: no shift
        for out, cfg in ((free, StackConfig()), (lattice, StackConfig().for_lattice())):
            r = refine_along_stack(model, normals, scan, scan_n, [1, 0, 0], query, cfg)
            out.append((np.max(np.abs(r.query_shift)), np.max(np.abs(r.query_shift) / r.query_std)))
    free, lattice = np.array(free), np.array(lattice)
    assert free[:, 0].max() > 0.5  # the failure this guards against
    assert lattice[:, 0].max() < 0.2, lattice
    assert lattice[:, 1].max() < 2.8, lattice  # within the reported uncertainty's coverage


def test_lattice_settings_are_derived_from_the_stack_settings():
    cfg = StackConfig(knot_spacing_mm=4.0, lattice_curvature_mm=0.002, lattice_info_cap=4.0)
    lat = cfg.for_lattice()
    assert (lat.curvature_mm, lat.info_cap, lat.cap_in_solve, lat.knot_spacing_mm) == (0.002, 4.0, True, 4.0)
    assert not cfg.cap_in_solve
