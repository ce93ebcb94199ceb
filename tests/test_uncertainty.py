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
