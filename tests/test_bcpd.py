"""BCPD / BCPD++: synthetic checks and agreement with the reference C program's outputs."""
from __future__ import annotations

import numpy as np
import pytest

from batloc.errors import InputError
from batloc.registration._downsample import downsample_indices, parse_downsample
from batloc.registration._estep import estep_dense, estep_kdtree, estep_nystrom
from batloc.registration.bcpd import BCPDConfig, BCPDInit, BCPDResult, bcpd


def _load(folder, name):
    return np.loadtxt(folder / name)


def _rot(rng, angle_deg):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.deg2rad(angle_deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K


def _sphere(rng, n):
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True) * np.array([30.0, 20.0, 10.0])


# --------------------------------------------------------------------------- reference cases
def test_fish2d_dense_matches_reference(shared_data):
    """Dense 2D case: our output equals the C program's to ~1e-6 of the shape's size."""
    d = shared_data / "bcpd_reference" / "fish2d"
    X, Y, Yref = _load(d, "fish-x.txt"), _load(d, "fish-y.txt"), _load(d, "y_demoA.txt")
    res = bcpd(X, Y, BCPDConfig(omega=0.0, beta=2.0, lmbd=2.0, gamma=3.0, tol=1e-6, max_iter=500))
    diag = np.linalg.norm(np.ptp(X, axis=0))
    err = np.linalg.norm(res.y - Yref, axis=1)
    # measured 3.9e-7 mean, 6.6e-7 max (diag 3.93); tolerance 1e-5 of the diagonal
    assert err.max() < 1e-5 * diag
    assert abs(res.n_iter - 55) <= 2  # reference: 55 loops
    assert res.sigma_normalized == pytest.approx(0.00255, rel=0.02)


@pytest.mark.slow
def test_monkey2000_dense_gauss_matches_reference(shared_data):
    d = shared_data / "bcpd_reference" / "probreg_monkey2000"
    X = _load(d, "monkey2000-target.txt")
    Y = _load(d, "monkey2000-source.txt")
    Yref = _load(d, "y_C_dense_gauss.txt")
    res = bcpd(X, Y, BCPDConfig(omega=0.1, beta=2.0, lmbd=200, gamma=10, tol=1e-6))
    diag = np.linalg.norm(np.ptp(X, axis=0))
    err = np.linalg.norm(res.y - Yref, axis=1)
    # measured: mean 4.8e-7, max 8.2e-7 (diag 3.65); tolerance 1e-5 of the diagonal
    assert err.max() < 1e-5 * diag
    assert abs(res.n_iter - 95) <= 2


def test_monkey_accelerated_in_distribution(shared_data):
    """-J300 -K70 -p -DB,2000,0.08 (BCPD++): random, so compare accuracy, not points."""
    d = shared_data / "bcpd_reference" / "monkey"
    X, Y = _load(d, "monkey-y.txt"), _load(d, "monkey-x.txt")
    Yref = _load(d, "y_pp_D2000.txt")
    cfg = BCPDConfig(omega=0.1, beta=2.0, lmbd=200, gamma=10, tol=1e-6, nystrom_p=300,
                     nystrom_g=70, kdtree=True, downsample="B,2000,0.08", seed=1)
    res = bcpd(X, Y, cfg)
    gt = np.linalg.norm(res.y - X, axis=1).mean()
    gt_ref = np.linalg.norm(Yref - X, axis=1).mean()  # 0.0171 (README)
    diag = np.linalg.norm(np.ptp(X, axis=0))
    # before registration the GT error is 0.66; ours must be as good as the reference's within 2x
    assert gt < 2.0 * gt_ref
    assert np.linalg.norm(res.y - Yref, axis=1).mean() < 0.01 * diag
    assert len(res.y_index) == 2000 and len(np.unique(res.y_index)) == 2000


# --------------------------------------------------------------------------- synthetic
def test_recovers_similarity_transform(rng):
    Y = _sphere(rng, 400)
    R = _rot(rng, 25.0)
    X = 1.3 * Y @ R.T + np.array([5.0, -3.0, 8.0])
    res = bcpd(X, Y, BCPDConfig(lmbd=1e4, beta=2.0, gamma=3.0, tol=1e-7))
    assert isinstance(res, BCPDResult)
    ang = np.degrees(np.arccos(np.clip((np.trace(res.R.T @ R) - 1) / 2, -1, 1)))
    assert ang < 0.5
    assert res.s == pytest.approx(1.3, rel=1e-2)
    assert np.median(np.linalg.norm(res.y - X, axis=1)) < 0.1  # mm, shape ~60 mm
    # v is small when lambda is large: the similarity explains everything
    assert np.abs(res.v).max() < 1.0


def _surface(rng, n):
    xy = rng.uniform(-30, 30, size=(n, 2))
    return np.column_stack([xy, 4 * np.sin(xy[:, 0] / 6) * np.cos(xy[:, 1] / 8)])


def test_nonrigid_query_interpolation_and_uncertainty(rng):
    """BCPD++: queries carried by the GP follow the true deformation; the std is far larger
    away from the data than on it."""
    def deform(p):
        q = p.copy()
        q[:, 2] += 3.0 * np.sin(p[:, 0] / 25.0)
        q[:, 0] += 0.04 * p[:, 1]
        return q

    Y = _surface(rng, 1500)
    X = deform(Y)[rng.permutation(1500)] + rng.normal(scale=0.05, size=(1500, 3))
    Qn = _surface(rng, 50)
    far = np.array([[0.0, 0.0, 300.0]])
    cfg = BCPDConfig(lmbd=200.0, beta=2.0, gamma=3.0, normalize="x", transform="rigid",
                     downsample="B,600,0.05", seed=3)
    res = bcpd(X, Y, cfg, query=np.vstack([Qn, far]))
    assert res.query_y.shape == (51, 3) and res.query_std.shape == (51,)
    before = np.median(np.linalg.norm(Qn - deform(Qn), axis=1))  # 1.4 mm
    err = np.median(np.linalg.norm(res.query_y[:50] - deform(Qn), axis=1))
    assert err < 0.6 * before
    assert res.query_std[50] > 10 * np.median(res.query_std[:50])
    assert res.s == pytest.approx(1.0)
    assert res.point_var.shape == (1500,) and np.all(res.point_var >= 0)
    assert len(res.y_index) == 600


def test_warm_start_from_a_fit_stays_there_in_few_loops(rng):
    """A warm start (``init``) from a converged fit starts where that fit ended: a few loops
    reproduce it, where the rest state needs many; a wrong-sized start is refused."""
    Y = _surface(rng, 800)
    X = Y + [2.0, -1.0, 0.5] + np.column_stack([np.zeros((800, 2)), 1.5 * np.sin(Y[:, 0] / 10)])
    cfg = BCPDConfig(lmbd=50.0, beta=2.0, gamma=3.0, normalize="x", transform="rigid", tol=1e-6, max_iter=300,
                     min_iter=30)
    cold = bcpd(X, Y, cfg)
    warm = bcpd(X, Y, cfg.model_copy(update={"min_iter": 2, "max_iter": 5}),
                init=BCPDInit(cold.y, cold.s, cold.R, cold.t, cold.sigma2))
    assert warm.n_iter <= 5 < cold.n_iter
    assert np.abs(warm.y - cold.y).max() < 0.05 * np.abs(X - Y).max()
    rest = bcpd(X, Y, cfg.model_copy(update={"min_iter": 2, "max_iter": 5}))  # the same loops from rest
    assert np.abs(rest.y - cold.y).max() > 5 * np.abs(warm.y - cold.y).max()
    with pytest.raises(InputError, match="warm start"):
        bcpd(X, Y, cfg, init=BCPDInit(cold.y[:10], cold.s, cold.R, cold.t, cold.sigma2))


def test_query_equals_source_rows_without_downsampling(rng):
    Y = _sphere(rng, 300)
    X = Y * 1.05 + 1.0
    res = bcpd(X, Y, BCPDConfig(gamma=2.0), query=Y[:20])
    np.testing.assert_allclose(res.query_y, res.y[:20], atol=1e-6)
    np.testing.assert_allclose(res.query_std ** 2, res.point_var[:20], rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("kernel", ["gauss", "imq", "rq"])
def test_kernels_and_accelerations_agree(rng, kernel):
    Y = _sphere(rng, 400)
    X = Y @ _rot(rng, 10).T + 2.0
    X[:, 2] += 0.05 * X[:, 0]
    beta = 2.0 if kernel == "gauss" else 1.0
    base = dict(lmbd=20.0, beta=beta, gamma=3.0, kernel=kernel, omega=0.05, seed=1)
    dense = bcpd(X, Y, BCPDConfig(**base))
    fast = bcpd(X, Y, BCPDConfig(**base, nystrom_g=100, nystrom_p=150, kdtree=True))
    assert np.median(np.linalg.norm(dense.y - X, axis=1)) < 0.5
    assert np.median(np.linalg.norm(fast.y - X, axis=1)) < 0.8


def test_estep_variants_agree(rng):
    X = rng.normal(size=(600, 3))
    Y = rng.normal(size=(500, 3))
    a = np.full(500, 1 / 500)
    d = estep_dense(X, Y, 4.0, a, 0.1, 50.0, block_entries=10_000)
    n = estep_nystrom(X, Y, 4.0, a, 0.1, 50.0, 300, rng)
    np.testing.assert_allclose(n.nu, d.nu, rtol=1e-3)
    np.testing.assert_allclose(n.PX, d.PX, atol=1e-3 * np.abs(d.PX).max())
    d2 = estep_dense(X, Y, 0.01, a, 0.1, 50.0)
    k = estep_kdtree(X, Y, 0.01, a, 0.1, 50.0, 40, 0.7)
    np.testing.assert_allclose(k.nup, d2.nup, atol=1e-6)
    np.testing.assert_allclose(k.PX, d2.PX, atol=1e-6)
    # P sums: a row of P plus the outlier share is one
    assert np.all(d.nup <= 1 + 1e-12)


def test_large_sets_are_not_dense_by_default():
    cfg = BCPDConfig()
    assert cfg.dense_max_points <= 5000 and cfg.dense_max_pairs <= 25_000_000


def test_dense_default_switches_to_accelerated_for_large_sets(rng):
    Y = _sphere(rng, 3001)
    X = Y + 0.5
    res = bcpd(X, Y, BCPDConfig(gamma=2.0, max_iter=5, min_iter=1, seed=0))
    assert res.rank_g <= BCPDConfig().auto_nystrom_g  # Nystrom, not a 3500^2 eigenproblem


def test_downsample_spec_and_indices(rng):
    s = parse_downsample("B,5000,0.02")
    assert (s.which, s.n, s.voxel, s.source, s.target) == ("B", 5000, 0.02, True, True)
    assert parse_downsample("y,10").voxel == 0.0
    for bad in ("Q,10,0.1", "B", "B,x,0.1", "B,10,-1"):
        with pytest.raises(ValueError):
            parse_downsample(bad)
    with pytest.raises(ValueError):
        BCPDConfig(downsample="B,0,0.1")
    P = np.vstack([rng.normal(size=(900, 3)) * 0.01, rng.normal(size=(100, 3)) + 5.0])
    idx = downsample_indices(P, 100, 0.5, rng)
    assert len(np.unique(idx)) == 100
    # voxel weighting: the sparse cluster gets far more than its 10 % share
    assert np.mean(idx >= 900) > 0.3


def test_bad_input_raises_input_error(rng):
    Y = rng.normal(size=(10, 3))
    with pytest.raises(InputError):
        bcpd(Y, np.full((10, 3), np.nan))
    with pytest.raises(InputError):
        bcpd(Y, rng.normal(size=(10, 2)))
    with pytest.raises(InputError):
        bcpd(Y, Y, query=np.zeros((3, 2)))


@pytest.mark.parametrize("cls, field, bad", [("bcpd", "omega", {"omega": 1.0}),
                                              ("fine", "n_points", {"n_points": 3})])
def test_configs_are_frozen_and_strict(cls, field, bad):
    from batloc.registration.fine import FineConfig

    Cfg = BCPDConfig if cls == "bcpd" else FineConfig
    cfg = Cfg()
    with pytest.raises(Exception):
        setattr(cfg, field, 5)
    with pytest.raises(Exception):
        Cfg(foo=1)
    with pytest.raises(Exception):
        Cfg(**bad)


def test_normals_term(rng):
    """Normals must come in pairs; with them the fit is still right (here: a shifted box
    surface, whose faces meet at right angles)."""
    from batloc.transforms import pca_normals

    Y = np.vstack([np.column_stack([rng.uniform(-20, 20, 150), rng.uniform(-20, 20, 150), np.full(150, z)])
                   for z in (-10.0, 10.0)] +
                  [np.column_stack([np.full(150, x), rng.uniform(-20, 20, 150), rng.uniform(-10, 10, 150)])
                   for x in (-20.0, 20.0)])
    X = Y + [0.7, -0.4, 0.9]
    ny = pca_normals(Y, Y, None, 12)
    nx = pca_normals(X, X, None, 12)
    assert np.median(np.abs(ny[:300, 2])) > 0.99  # the z faces' normals are along z
    with pytest.raises(InputError):
        bcpd(X, Y, normals_x=nx)
    cfg = BCPDConfig(lmbd=50.0, beta=2.0, gamma=3.0, normalize="x", transform="rigid")
    res = bcpd(X, Y, cfg, normals_x=nx, normals_y=ny)
    assert np.median(np.linalg.norm(res.y - X, axis=1)) < 0.2


def test_field_transform_matches_query(rng):
    Y = _surface(rng, 400)
    X = Y + [0.5, 0.0, 1.0]
    Q = _surface(rng, 30)
    res = bcpd(X, Y, BCPDConfig(gamma=3.0, downsample="B,200,0.05", seed=1), query=Q)
    P, std = res.deformation.transform(Q, return_std=True)
    np.testing.assert_allclose(P, res.query_y, atol=1e-9)
    np.testing.assert_allclose(std, res.query_std, atol=1e-12)
    np.testing.assert_allclose(res.deformation.transform(Y), res.y, atol=1e-9)


def test_estep_same_result_on_any_number_of_threads(rng):
    """The E-steps cut the work into fixed ranges: 1 thread and 3 threads agree bit for bit."""
    X = rng.normal(size=(3000, 3))
    Y = rng.normal(size=(400, 3))
    a = np.full(400, 1 / 400)
    for f in (lambda w: estep_dense(X, Y, 0.5, a, 0.1, 50.0, block_entries=50_000, workers=w),
              lambda w: estep_kdtree(X, Y, 0.05, a, 0.1, 50.0, 100, 1.5, workers=w),
              lambda w: estep_nystrom(X, Y, 2.0, a, 0.1, 50.0, 200, np.random.default_rng(3), workers=w)):
        one, three = f(1), f(3)
        for name in ("nu", "nup", "PX"):
            assert np.array_equal(getattr(one, name), getattr(three, name)), name
    # and the several-range result is the single-range one up to rounding
    from batloc import _threads

    ref = estep_dense(X, Y, 0.5, a, 0.1, 50.0, block_entries=10**9, workers=1)
    split = estep_dense(X, Y, 0.5, a, 0.1, 50.0, workers=3)
    np.testing.assert_allclose(split.nu, ref.nu, rtol=1e-12)
    np.testing.assert_allclose(split.PX, ref.PX, rtol=1e-12, atol=1e-14)
    assert _threads.CHUNKS > 1


def test_nystrom_sigma2_terms_from_one_product(rng):
    """pxx (sum_n p_mn |x_n|^2) comes with nu and PX from the same low-rank product: the sigma^2
    numerator sum_m pxx - 2 PX.y + nu |y|^2 is a weighted sum of squared distances and matches
    the exact one where the approximation is good (large sigma)."""
    X = rng.normal(size=(800, 3))
    Y = X[:600] + 0.05 * rng.normal(size=(600, 3))
    a = np.full(600, 1 / 600)
    n = estep_nystrom(X, Y, 1.0, a, 0.0, 50.0, 400, rng)
    d = estep_dense(X, Y, 1.0, a, 0.0, 50.0)

    def num(e, pxx):
        return pxx - 2 * np.sum(e.PX * Y) + e.nu @ np.einsum("ij,ij->i", Y, Y)

    xx = np.einsum("ij,ij->i", X, X)
    exact = num(d, d.nup @ xx)
    assert num(n, n.pxx.sum()) == pytest.approx(exact, rel=0.02)
    assert n.pxx.shape == (600,) and np.all(n.pxx >= 0)
    assert d.pxx is None


def test_high_rank_kernel_cg_matches_direct_solve(rng, monkeypatch, caplog):
    """A dense imq kernel keeps most of its spectrum: the displacement update then runs by
    preconditioned CG; it agrees with the direct Cholesky solve to rounding, on 1 or 2 threads."""
    import logging

    from batloc.registration import bcpd as bcpd_mod

    Y = _sphere(rng, 700)
    X = (Y * [1.1, 0.95, 1.0] + 0.3 * np.sin(Y[:, [1, 2, 0]] / 5.0)) @ _rot(rng, 20).T + [2.0, -1.0, 0.5]
    cfg = BCPDConfig(omega=0.1, beta=1.0, lmbd=200, gamma=10, tol=1e-6, kernel="imq", threads=1)
    with caplog.at_level(logging.DEBUG, logger="batloc.registration.bcpd"):
        cg = bcpd(X, Y, cfg)
    assert cg.rank_g >= bcpd_mod.PCG_MIN_RANK
    n_cg = [int(r.getMessage().split(", ")[1].split()[0]) for r in caplog.records if "G solves" in r.getMessage()]
    assert n_cg and n_cg[-1] > 0  # CG did run
    cg2 = bcpd(X, Y, cfg.model_copy(update={"threads": 2}))
    assert np.array_equal(cg.y, cg2.y)
    monkeypatch.setattr(bcpd_mod, "PCG_MIN_RANK", 10**9)
    direct = bcpd(X, Y, cfg)
    assert direct.n_iter == cg.n_iter
    scale = np.linalg.norm(np.ptp(X, axis=0))
    assert np.abs(cg.y - direct.y).max() < 1e-9 * scale
    np.testing.assert_allclose(cg.point_var, direct.point_var, rtol=1e-5)  # final sigma ~1e-7: var is tiny
