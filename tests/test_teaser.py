"""TEASER++ against the original implementation's data and results (teaser_reference)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from batloc.registration.teaser import TeaserConfig, teaser_register
from batloc.transforms import rotation_error_deg


def _disp(R1, t1, R2, t2, p):
    """Largest displacement (data units) between two transforms over the points p."""
    return float(np.linalg.norm((p @ R1.T + t1) - (p @ R2.T + t2), axis=1).max())


@pytest.mark.parametrize("k", range(1, 7))
def test_upstream_benchmarks_unknown_scale(shared_data, k):
    z = np.load(shared_data / f"teaser_reference/bench_npz/benchmark_{k}.npz")
    nb = float(z["noise_bound"])
    r = teaser_register(z["src"], z["dst"], TeaserConfig(noise_bound=nb, estimate_scaling=True))
    assert r.valid
    gt = np.flatnonzero(z["inlier_mask"])
    assert set(gt) <= set(r.max_clique)
    assert np.all(z["inlier_mask"][r.inliers])            # no outlier among the final inliers
    assert abs(r.scale - float(z["s_gt"])) <= 2 * nb / np.ptp(z["src"], axis=0).max() + 1e-9
    assert rotation_error_deg(r.rotation, z["R_gt"]) < 1.0
    assert np.linalg.norm(r.translation - z["t_gt"]) <= nb
    # every ground-truth inlier is explained within the noise bound by our estimate
    res = np.linalg.norm(z["dst"][gt] - (r.scale * z["src"][gt] @ r.rotation.T + r.translation), axis=1)
    assert res.max() <= 3 * nb


def test_3dmatch_fpfh_correspondences(shared_data):
    """981 real FPFH correspondences: same max clique as TEASER++ (108) and the same pose
    within the noise bound (0.05 m)."""
    z = np.load(shared_data / "teaser_reference/bench_npz/fpfh_3dmatch_cloud_bin_0_to_4.npz")
    nb = float(z["noise_bound"])
    r = teaser_register(z["src"], z["dst"], TeaserConfig(noise_bound=nb))
    assert r.max_clique_size == 108
    T = z["T_teaser"]
    assert np.linalg.norm(r.translation - T[:3, 3]) <= nb
    assert _disp(r.rotation, r.translation, T[:3, :3], T[:3, 3], z["src"][r.inliers]) <= 2 * nb
    assert rotation_error_deg(r.rotation, T) < 1.0


def test_large_model_1000_points(shared_data):
    z = np.load(shared_data / "teaser_reference/bench_npz/registration_test_1000point.npz")
    nb = float(z["noise_bound"])
    r = teaser_register(z["src"], z["dst"], TeaserConfig(noise_bound=nb))
    assert r.valid and len(r.inliers) >= 3
    res = np.linalg.norm(z["dst"][r.inliers] - (z["src"][r.inliers] @ r.rotation.T + r.translation), axis=1)
    assert res.max() <= nb * 1.0000001


def test_synthetic_sweep_matches_original(shared_data):
    """All 60 synthetic inputs: the exact max clique has the original's size wherever the
    original succeeded, and the pose agrees with its pose within the noise bound."""
    base = shared_data / "teaser_reference"
    rows = [json.loads(line) for line in open(base / "results/upstream_PMC_EXACT_1thread.jsonl")]
    assert len(rows) == 60
    n_checked = 0
    for row in rows:
        z = np.load(base / row["file"])
        nb = float(z["noise_bound"])
        r = teaser_register(z["src"], z["dst"], TeaserConfig(noise_bound=nb))
        ok_up = row["rot_err_deg"] < 1.0 and row["trans_err"] < nb
        if not ok_up:
            continue
        n_checked += 1
        assert r.max_clique_size == row["max_clique_size"], row["file"]
        assert r.clique_optimal
        Ru, tu = np.array(row["R"]), np.array(row["t"])
        assert np.linalg.norm(r.translation - tu) <= nb, row["file"]
        assert _disp(r.rotation, r.translation, Ru, tu, z["src"][z["inlier_mask"]]) <= nb, row["file"]
        assert rotation_error_deg(r.rotation, z["R_gt"]) < 1.0, row["file"]
        assert np.all(z["inlier_mask"][r.inliers]), row["file"]
    assert n_checked >= 55


def test_bad_input_raises():
    from batloc.errors import InputError

    with pytest.raises(InputError):
        teaser_register(np.zeros((5, 3)), np.zeros((4, 3)))
    with pytest.raises(InputError):
        teaser_register(np.full((5, 3), np.nan), np.zeros((5, 3)))


def test_too_few_correspondences_is_invalid_not_an_error():
    r = teaser_register(np.eye(3)[:2], np.eye(3)[:2], TeaserConfig(noise_bound=0.01))
    assert not r.valid
    np.testing.assert_array_equal(r.transform, np.eye(4))
    assert r.inliers.size == 0


def test_certify_through_teaser_register(shared_data):
    z = np.load(shared_data / "teaser_reference/synthetic/bunny_N500_out90_k1.npz")
    cfg = TeaserConfig(noise_bound=float(z["noise_bound"]), certify=True,
                       certify_max_tims=100)
    r = teaser_register(z["src"], z["dst"], cfg)
    assert r.certificate is not None and r.certificate.certified
    assert r.certificate.suboptimality <= cfg.certify_tolerance
    assert r.timings["certification"] > 0
    skipped = teaser_register(z["src"], z["dst"], cfg.model_copy(update={"certify_max_tims": 10}))
    assert skipped.certificate is not None and not skipped.certificate.certified
    assert teaser_register(z["src"], z["dst"], cfg.model_copy(update={"certify": False})).certificate is None


def test_warm_up_runs():
    from batloc.registration.teaser import warm_up

    assert warm_up() >= 0.0
