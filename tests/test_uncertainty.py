import numpy as np

from batloc.uncertainty import UncertaintyConfig, calibrated_sigma


def test_sigma_grows_where_the_scan_saw_little_and_never_undercuts_the_posterior():
    cfg = UncertaintyConfig()
    post = np.array([0.05, 0.05, 0.05, 2.0])
    seen = np.array([100, 10, 0, 100])
    s = calibrated_sigma(post, seen, cfg)
    assert s[0] < s[1] < s[2]
    assert np.all(s >= cfg.posterior_scale * post)
    assert s[0] >= cfg.floor_mm
    assert np.isclose(s[2], np.sqrt(0.05 ** 2 + cfg.floor_mm ** 2 + cfg.visibility_mm ** 2))
