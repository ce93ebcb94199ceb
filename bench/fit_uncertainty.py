"""Fit the calibrated uncertainty's coefficients (batloc.uncertainty) on digital-twin cases.

Runs preset B on twin cases drawn as in bench_pipeline.py (seeds 300-305 by default: not the
seeds Table 2 reports) with the calibrated terms switched off, so the result's sigma is the
registration's own posterior (BCPD's and the along-stack step's); cases that a gate other than
the sigma gate rejects are left out (they never reach the robot). For every support point it
records the 3D error ``e``, that posterior ``sigma_post`` and ``n_seen`` (scan points within
the unseen-region gate's radius), and fits ``floor`` and ``visibility`` of::

    sigma^2 = sigma_post^2 + floor^2 + visibility^2 / (n_seen + 1)

by maximum likelihood, the 3D error of a point being Maxwell distributed with that per-coordinate
sigma (``p(e) = sqrt(2/pi) e^2 / sigma^3 exp(-e^2 / 2 sigma^2)``): the fit is
:func:`batloc.uncertainty.fit_uncertainty`, the one ``batloc calibrate uncertainty`` runs on a
real cell's cases.

    .venv/bin/python bench/fit_uncertainty.py [--seeds 300-305]

Writes bench/results/uncertainty_fit.md; the coefficients go into UncertaintyConfig by hand.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from batloc.uncertainty import calibrated_sigma, coverage, fit_uncertainty  # noqa: E402

from _env import machine_header, md_table  # noqa: E402
from bench_pipeline import draw_case  # noqa: E402


def collect(seeds, cache: Path):
    from scipy.spatial import cKDTree

    from batloc.config import get_preset
    from batloc.evaluate import Truth, point_errors
    from batloc.pipeline import localize
    from batloc.reference import build_reference

    cfg = get_preset("B")
    cfg = cfg.model_copy(update={"uncertainty": cfg.uncertainty.model_copy(
        update={"floor_mm": 0.0, "visibility_mm": 0.0})})
    rows = []
    for seed in seeds:
        for kind in ("pouch", "prismatic"):
            case = draw_case(seed, kind, 15.0)
            ref = build_reference(case.reference_mesh, cfg.reference, cache_dir=cache)
            res = localize(ref, case.points, views=case.views, calibration=case.calibration, config=cfg)
            e = point_errors(res, Truth(case.truth.ids, {"camera": case.truth.camera}), "camera").errors_mm
            tree = cKDTree(res.extras["scan"].points)
            seen = np.array([len(ix) for ix in tree.query_ball_point(res.points.camera, cfg.gates.seen_radius_mm)])
            tripped = [k for k, v in res.quality["gates"].items() if not v["ok"] and k != "max_sigma_mm"]
            print(f"{kind:9s} seed {seed}: median {np.median(e):.2f} max {e.max():.2f} mm"
                  + (f" (left out: {', '.join(tripped)} gate)" if tripped else ""), flush=True)
            if not tripped:  # cases the other gates reject never reach the robot
                rows.append((kind, seed, e, np.asarray(res.points.sigma_mm), seen))
    return rows


def _se(v):
    return "n/a (at 0)" if v is None else f"{v:.2f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="300-305")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "uncertainty_fit.md"))
    a = ap.parse_args(argv)
    lo, hi = (int(x) for x in a.seeds.split("-"))
    header = machine_header()
    rows = collect(range(lo, hi + 1), Path(a.out).parent / ".cache")
    e = np.concatenate([r[2] for r in rows])
    sp = np.concatenate([r[3] for r in rows])
    seen = np.concatenate([r[4] for r in rows])
    case = np.concatenate([[f"{r[0]} {r[1]}"] * len(r[2]) for r in rows])
    cfg, rep = fit_uncertainty(e, sp, seen, cases=case)
    floor, vis = cfg.floor_mm, cfg.visibility_mm
    sig = calibrated_sigma(sp, seen, cfg)
    cover = [[k, f"{coverage(e, sig, k):.3f}", f"{coverage(e, sp, k):.3f}"] for k in (1.6, 2.0, 2.8, 3.4)]
    text = ["# Calibrated uncertainty: fit\n", header,
            f"- {len(rows)} cases (seeds {a.seeds}, pouch and prismatic, preset B), {len(e)} support points\n",
            f"- reproduce: `.venv/bin/python bench/fit_uncertainty.py --seeds {a.seeds}`\n",
            f"\n**floor = {floor:.2f} mm, visibility = {vis:.2f} mm** (maximum likelihood, Maxwell law; "
            f"standard errors {_se(rep['floor_se_mm'])} and {_se(rep['visibility_se_mm'])} mm)\n\n",
            f"Median error {np.median(e):.2f} mm, max {e.max():.2f} mm; median posterior sigma {np.median(sp):.2f} mm.\n\n",
            "Fraction of points with error within k sigma (a Maxwell law puts 2.8 sigma at 95 %, 3.4 at 99 %):\n\n",
            md_table(["k", "calibrated sigma", "posterior only"], cover)]
    Path(a.out).write_text("".join(text))
    print("".join(text[4:]))


if __name__ == "__main__":
    main()
