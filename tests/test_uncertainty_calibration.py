"""``batloc calibrate uncertainty``: refit floor/visibility by maximum likelihood on a cell's own
cases with measured truth (synthetic folders whose errors follow a known Maxwell law)."""
import json
import re
from pathlib import Path

import numpy as np
import pytest

from batloc.cli import main
from batloc.config import get_preset, load_config
from batloc.errors import InputError
from batloc.uncertainty import (
    MIN_CASES,
    MIN_POINTS,
    UncertaintyConfig,
    calibrated_sigma,
    coverage,
    fit_uncertainty,
    read_truth_cases,
)

TRUE = UncertaintyConfig(floor_mm=0.25, visibility_mm=1.5)


def draw(rng, n, cfg=TRUE):
    """Posterior sigmas, seen counts (log-uniform 0..300) and 3D errors drawn from the Maxwell law
    of ``calibrated_sigma(., ., cfg)``: (errors (n, 3) vectors, sigma_post, n_seen)."""
    sp = rng.uniform(0.05, 0.3, n)
    seen = np.round(np.exp(rng.uniform(0, np.log(301), n))).astype(int) - 1
    s = calibrated_sigma(sp, seen, cfg)
    return rng.normal(size=(n, 3)) * s[:, None], sp, seen


def test_coverage_counts_errors_within_k_sigma():
    e = np.array([0.5, 1.0, 2.7, 3.0])
    assert coverage(e, np.ones(4)) == 0.75
    assert coverage(e, np.ones(4), k=1.0) == 0.5
    assert np.isnan(coverage([], []))


def test_fit_recovers_known_coefficients_and_coverage():
    rng = np.random.default_rng(16)
    vec, sp, seen = draw(rng, 600)
    e = np.linalg.norm(vec, axis=1)
    cfg, rep = fit_uncertainty(e, sp, seen, cases=np.arange(600) % 12)
    assert rep["converged"] and rep["n_points"] == 600 and rep["n_cases"] == 12
    assert abs(cfg.floor_mm - 0.25) < 0.05 and abs(cfg.visibility_mm - 1.5) < 0.2
    # the standard errors are honest: the truth lies within 4 of them
    assert abs(cfg.floor_mm - 0.25) < 4 * rep["floor_se_mm"]
    assert abs(cfg.visibility_mm - 1.5) < 4 * rep["visibility_se_mm"]
    assert cfg.posterior_scale == 1.0
    assert 0.93 <= rep["coverage"] <= 0.97
    # the posterior alone is far too optimistic here
    assert coverage(e, sp) < 0.6


def test_fit_finds_a_zero_floor():
    rng = np.random.default_rng(3)
    vec, sp, seen = draw(rng, 400, UncertaintyConfig(floor_mm=0.0, visibility_mm=2.0))
    cfg, rep = fit_uncertainty(np.linalg.norm(vec, axis=1), sp, seen)
    assert cfg.floor_mm < 0.08 and abs(cfg.visibility_mm - 2.0) < 0.25


def test_too_little_data_is_refused_naming_the_requirement():
    rng = np.random.default_rng(1)
    vec, sp, seen = draw(rng, 40)
    e = np.linalg.norm(vec, axis=1)
    with pytest.raises(InputError, match=f"29 points.*at least {MIN_POINTS} points.*at least {MIN_CASES} cases"):
        fit_uncertainty(e[:29], sp[:29], seen[:29])
    with pytest.raises(InputError, match="40 points from 2 cases; need at least 30 points"):
        fit_uncertainty(e, sp, seen, cases=np.arange(40) % 2)
    with pytest.raises(InputError, match="one value per point"):
        fit_uncertainty(e, sp[:-1], seen)
    with pytest.raises(InputError, match="finite"):
        fit_uncertainty(np.r_[e[:-1], np.nan], sp, seen)


# ---- folders of cases


def write_case(d: Path, rng, n, *, status="ok", truth_ids=None, scale=1.0, contact_mm=None, robot=True):
    """One case folder: result.json (schema batloc.localization/2; sigma_mm = the posterior alone, as a
    miscalibrated cell would report) and truth.csv (robot frame, mm; times ``scale``)."""
    vec, sp, seen = draw(rng, n)
    truth = rng.uniform(-300, 300, (n, 3)) + [0, 0, 500]
    ids = [f"p{i}" for i in range(n)]
    params = get_preset("B").model_dump(mode="json")
    pts = [{"id": pid, "status": "ok", "reasons": [], "reference": [0.0, 0.0, 0.0], "sigma_mm": float(sp[i])}
           | ({"robot": (truth[i] + vec[i]).tolist(), "camera": truth[i].tolist()}
              if status != "rejected" and robot else {})
           for i, pid in enumerate(ids)]
    per = [{"id": pid, "displacement_mm": 1.0, "seen_points": int(seen[i]), "sigma_posterior_mm": float(sp[i]),
            "contact_distance_mm": contact_mm, "hidden_by_fixture": False} for i, pid in enumerate(ids)]
    d.mkdir(parents=True)
    (d / "result.json").write_text(json.dumps({"schema": "batloc.localization/2", "status": status, "reasons": [],
                                               "points": pts, "quality": {"per_point": per}, "parameters": params}))
    keep = range(n) if truth_ids is None else truth_ids
    rows = ["id,robot_x,robot_y,robot_z,probe"] + [
        f"{ids[i]},{truth[i][0] * scale:.5f},{truth[i][1] * scale:.5f},{truth[i][2] * scale:.5f},tip1" for i in keep]
    (d / "truth.csv").write_text("\n".join(rows) + "\n")


@pytest.fixture
def cases_dir(tmp_path):
    rng = np.random.default_rng(2026)
    root = tmp_path / "cases"
    for c in range(12):
        write_case(root / f"case{c:02d}", rng, 50)
    write_case(root / "rejected", rng, 50, status="rejected")
    write_case(root / "partial_truth", rng, 20, truth_ids=range(10))  # 10 points not probed
    (root / "notes").mkdir()  # no result.json / truth.csv
    return root


def test_read_truth_cases_skips_what_it_cannot_use(cases_dir):
    tc = read_truth_cases(cases_dir)
    assert tc.n_cases == 13 and len(tc.errors_mm) == 12 * 50 + 10
    assert dict(tc.skipped) == {"notes": "needs result.json and truth.csv",
                                "rejected": "rejected result (no coordinates)"}
    assert np.all(tc.contact_sigma_mm == 0)
    assert set(tc.ids[tc.case == "partial_truth"]) == {f"p{i}" for i in range(10)}


def test_contact_term_is_read_from_the_result(tmp_path):
    write_case(tmp_path / "c" / "a", np.random.default_rng(0), 5, contact_mm=7.5)
    tc = read_truth_cases(tmp_path / "c")
    p = get_preset("B").contact
    assert np.allclose(tc.contact_sigma_mm, p.sigma_mm * (1 - 7.5 / p.sigma_radius_mm))


def test_cli_writes_a_config_that_load_config_accepts(cases_dir, tmp_path, capsys):
    out = tmp_path / "unc.toml"
    assert main(["calibrate", "uncertainty", str(cases_dir), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "610 points from 13 cases (2 skipped" in text
    before = float(text.split("before ")[1].split()[0])
    after = float(text.split("after ")[1].split()[0])
    assert before < 0.6 and 0.92 <= after <= 0.98
    cfg = load_config(out)
    assert cfg.uncertainty != get_preset("B").uncertainty
    assert abs(cfg.uncertainty.floor_mm - 0.25) < 0.06 and abs(cfg.uncertainty.visibility_mm - 1.5) < 0.25
    assert cfg.uncertainty.posterior_scale == 1.0
    # everything else stays the preset's
    assert cfg.model_copy(update={"uncertainty": get_preset("B").uncertainty}) == get_preset("B")


@pytest.mark.parametrize("make, message", [
    (lambda root: None, "not a folder"),
    (lambda root: root.mkdir(), "no usable case"),
    (lambda root: write_case(root / "a", np.random.default_rng(0), 40, status="rejected"),
     "no usable case.*a: rejected result"),
    (lambda root: write_case(root / "a", np.random.default_rng(0), 40, robot=False), "no camera_to_robot"),
    (lambda root: write_case(root / "a", np.random.default_rng(0), 40, scale=0.001), "metres"),
    (lambda root: [write_case(root / f"c{i}", np.random.default_rng(i), 10) for i in range(2)],
     "20 points from 2 cases; need at least 30 points"),
])
def test_cli_bad_folders_exit_2_in_one_line(tmp_path, capsys, make, message):
    root = tmp_path / "cases"
    make(root)
    out = tmp_path / "unc.toml"
    assert main(["calibrate", "uncertainty", str(root), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert re.search(message, err), err
    assert not out.exists()


def test_cli_malformed_truth_is_named(tmp_path, capsys):
    root = tmp_path / "cases"
    write_case(root / "a", np.random.default_rng(0), 40)
    (root / "a" / "truth.csv").write_text("id,x,y,z\np0,1,2,3\n")
    assert main(["calibrate", "uncertainty", str(root), "--out", str(tmp_path / "u.toml")]) == 2
    assert "truth.csv: needs a header with columns id,robot_x,robot_y,robot_z" in capsys.readouterr().err
