"""Fine stage: fine_register (the deform stage) on a synthetic box module whose stack grew along z."""
from __future__ import annotations

import numpy as np
import pytest

from batloc.errors import InputError
from batloc.registration.deform import DeformationFit, fit_deformation
from batloc.registration.fine import FineConfig, FineResult, fine_register
from batloc.registration.lateral import LateralConfig
from batloc.registration.stack import StackConfig
from batloc.types import Cloud


def _box_surface(rng, n, size=(60.0, 40.0, 100.0)):
    """Points on the surface of a box with grooves every 10 mm along z (cell boundaries)."""
    sx, sy, sz = size
    areas = np.array([sy * sz, sy * sz, sx * sz, sx * sz, sx * sy, sx * sy])
    face = rng.choice(6, size=n, p=areas / areas.sum())
    u, v = rng.uniform(-0.5, 0.5, size=(2, n))
    p = np.zeros((n, 3))
    for f, (a, b, c) in enumerate([(0, 1, 2), (0, 1, 2), (1, 0, 2), (1, 0, 2), (2, 0, 1), (2, 0, 1)]):
        m = face == f
        sgn = 1 if f % 2 == 0 else -1
        p[m, a] = sgn * size[a] / 2
        p[m, b] = u[m] * size[b]
        p[m, c] = v[m] * size[c]
    groove = np.abs(((p[:, 2] + sz / 2) % 10.0) - 5.0) < 1.0
    for f, a in ((0, 0), (1, 0), (2, 1), (3, 1)):
        m = (face == f) & groove
        p[m, a] -= np.sign(p[m, a]) * 1.5
    return p + [0.0, 0.0, sz / 2]


def _grow(p, growth=6.0, height=100.0):
    q = p.copy()
    q[:, 2] *= 1.0 + growth / height
    return q


def test_fine_register_follows_stack_growth(rng):
    ref = _box_surface(rng, 6000)
    scan = _grow(_box_surface(rng, 20000)) + rng.normal(scale=0.1, size=(20000, 3))
    query = _box_surface(rng, 30)
    fit = fine_register(ref, scan, query, FineConfig(n_points=1000))
    assert isinstance(fit, DeformationFit) and isinstance(fit.fine, FineResult)
    assert fit.stack is None and fit.lateral is None  # no stack axis: BCPD++ alone
    res = fit.fine
    np.testing.assert_array_equal(fit.points, res.query_deformed)
    assert res.query_deformed.shape == (30, 3) and res.query_sigma_mm.shape == (30,)
    before = np.linalg.norm(query - _grow(query), axis=1)
    err = np.linalg.norm(res.query_deformed - _grow(query), axis=1)
    assert np.median(err) < 0.5 * np.median(before)
    assert res.source_deformed.shape == (len(res.source_index), 3)
    assert res.residual_mm < 1.0
    assert 0.9 <= res.coverage <= 1.0
    assert np.all(res.query_sigma_mm > 0) and np.all(np.isfinite(res.query_sigma_mm))
    assert res.n_iter >= 1 and res.timings["total"] > 0
    # the same deformation for any other points (e.g. the full-density model for display)
    np.testing.assert_allclose(res.deformation.transform(query), res.query_deformed, atol=1e-8)
    assert res.deformation.transform(ref).shape == ref.shape


def _box_normals(p, size=(60.0, 40.0, 100.0)):
    """Outward normals of _box_surface's points (the face the point is nearest to)."""
    half = np.array(size) / 2
    c = p - [0.0, 0.0, size[2] / 2]
    k = np.argmax(np.abs(c) / half, axis=1)
    n = np.zeros_like(p)
    n[np.arange(len(p)), k] = np.sign(c[np.arange(len(p)), k])
    return n


def test_fine_register_with_the_stack_axis_runs_the_corrections_as_localize_does(rng):
    """Given the stack axis, fine_register is the deform stage localize runs: BCPD++, along the
    stack, sideways; the same numbers as fit_deformation with the pipeline's settings."""
    ref = _box_surface(rng, 6000)
    scan = _grow(_box_surface(rng, 20000)) + rng.normal(scale=0.1, size=(20000, 3))
    query = _box_surface(rng, 30)
    rn, qn, sn = _box_normals(ref), _box_normals(query), _box_normals(scan / [1.0, 1.0, 1.06])
    axis = np.array([0.0, 0.0, 1.0])
    cfg = FineConfig(n_points=1000)
    fit = fine_register(ref, scan, query, cfg, reference_normals=rn, scan_normals=sn, query_normals=qn,
                        stack_axis=axis)
    assert fit.stack is not None and fit.lateral is not None
    assert fit.info["stack_correspondences"] > 100 and "max_sideways_removed_mm" in fit.info
    same = fit_deformation(ref, rn, Cloud(scan, sn), query, qn, axis, fine=cfg, stack=StackConfig(),
                           lateral=LateralConfig())
    np.testing.assert_array_equal(fit.points, same.points)
    np.testing.assert_array_equal(fit.sigma_posterior_mm, same.sigma_posterior_mm)
    err = np.linalg.norm(fit.points - _grow(query), axis=1)
    err_bcpd = np.linalg.norm(fit.fine.query_deformed - _grow(query), axis=1)
    assert np.median(err) < 0.5 and np.median(err) <= np.median(err_bcpd) + 0.1
    assert np.all(fit.sigma_posterior_mm >= fit.fine.query_sigma_mm)  # the stack step's std and misfit added


def test_the_corrections_on_an_earlier_bcpd_fit_are_the_whole_fit(rng):
    """A fit without the corrections (a rival's, in the deformed check), then the corrections on
    its BCPD++ result (fine_result=): the same numbers as the whole deform stage at once."""
    ref = _box_surface(rng, 6000)
    scan = _grow(_box_surface(rng, 20000)) + rng.normal(scale=0.1, size=(20000, 3))
    query = _box_surface(rng, 30)
    rn, qn, sn = _box_normals(ref), _box_normals(query), _box_normals(scan / [1.0, 1.0, 1.06])
    axis, cfg, cloud = np.array([0.0, 0.0, 1.0]), FineConfig(n_points=1000), Cloud(scan, sn)
    whole = fit_deformation(ref, rn, cloud, query, qn, axis, fine=cfg, stack=StackConfig(), lateral=LateralConfig())
    field = fit_deformation(ref, rn, cloud, query, qn, axis, fine=cfg, stack=StackConfig(enabled=False),
                            lateral=LateralConfig(enabled=False))
    assert field.stack is None and field.lateral is None
    np.testing.assert_array_equal(field.points, whole.fine.query_deformed)  # BCPD++ alone
    later = fit_deformation(ref, rn, cloud, query, qn, axis, fine=cfg, stack=StackConfig(), lateral=LateralConfig(),
                            fine_result=field.fine)
    assert later.fine is field.fine and "bcpd_plus" in later.timings_s
    for name in ("points", "normals", "sigma_posterior_mm", "model"):
        np.testing.assert_array_equal(getattr(later, name), getattr(whole, name))
    assert not np.array_equal(later.points, field.points)  # the corrections moved them


def test_deform_rows_reuses_the_sampled_rows_and_equals_the_field(rng):
    """deform_rows gives what the fitted field gives on those rows of the posed reference: the
    rows the corrections sampled come from the fit (sample_deformed), the rest are computed; with
    a sample smaller than the reference (max_model_points) both kinds occur."""
    ref = _box_surface(rng, 6000)
    scan = _grow(_box_surface(rng, 20000)) + rng.normal(scale=0.1, size=(20000, 3))
    query = _box_surface(rng, 30)
    rn, qn, sn = _box_normals(ref), _box_normals(query), _box_normals(scan / [1.0, 1.0, 1.06])
    fit = fit_deformation(ref, rn, Cloud(scan, sn), query, qn, np.array([0.0, 0.0, 1.0]),
                          fine=FineConfig(n_points=1000), stack=StackConfig(max_model_points=4000),
                          lateral=LateralConfig())
    assert len(fit.sample_rows) == 4000 and fit.sample_deformed.shape == (4000, 3)
    rows = np.arange(0, len(ref), 2)
    assert 0 < np.isin(rows, fit.sample_rows).sum() < len(rows)
    np.testing.assert_allclose(fit.deform_rows(ref, rows), fit.deform(ref[rows]), rtol=0, atol=1e-9)
    assert np.abs(fit.deform(ref[rows]) - ref[rows]).max() > 1.0  # the field does move them
    bare = fit_deformation(ref, rn, Cloud(scan, sn), query, qn, None, fine=FineConfig(n_points=1000),
                           stack=StackConfig(), lateral=LateralConfig())
    assert len(bare.sample_rows) == 0  # no corrections: nothing sampled, every row computed
    np.testing.assert_allclose(bare.deform_rows(ref, rows), bare.deform(ref[rows]), rtol=0, atol=1e-9)


def test_fine_register_rejects_bad_arrays(rng):
    ref = rng.normal(size=(100, 3)) * 10
    with pytest.raises(InputError):
        fine_register(ref, ref[:, :2], ref[:3])
    bad = ref.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InputError):
        fine_register(ref, bad, ref[:3])
