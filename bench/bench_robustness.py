"""Robustness sweep (issue 7): outcome against depth noise, flying pixels (outliers), number of
views and the module's initial yaw on the table, one factor at a time from the twin's defaults, preset B.

Per setting, over the same modules (2 pouch + 2 prismatic): how many came back ok, how many of
those had every support point within 2 mm of truth, and the median / worst error of the ok ones.

    .venv/bin/python bench/bench_robustness.py [--modules 4]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _env import machine_header, md_table  # noqa: E402


def main(argv=None):
    from batloc.config import get_preset
    from batloc.evaluate import Truth, point_errors
    from batloc.pipeline import localize, warm_up
    from batloc.reference import build_reference
    from batloc.sim import ModuleSpec, SimConfig, simulate_case

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--modules", type=int, default=4)
    a = ap.parse_args(argv)
    header = machine_header()
    warm_up()
    cfg = get_preset("B")
    cache = Path(__file__).parent / "results" / ".cache"
    specs = [ModuleSpec.pouch(12), ModuleSpec.prismatic(8)] * (a.modules // 2)
    sweeps = [("depth noise x nominal", "depth_noise_mm", [(f"{k}x", {"depth_noise_mm": 0.1 * k}) for k in (1, 2, 3, 5)]),
              ("flying pixels", "flying", [(f"{p:.0%}", {"flying_pixel_fraction": p}) for p in (0.01, 0.03, 0.05, 0.1)]),
              ("views", "views", [(str(n), {"n_views": n}) for n in (8, 6, 4)]),
              ("initial yaw on the table (deg; offset drawn)", "yaw_deg",
               [(f"{y}", {"yaw_deg": float(y)}) for y in (0, 45, 90, 135, 180, 225, 270, 315)])]
    rows = []
    for title, _, settings in sweeps:
        for label, over in settings:
            errs, ok, good = [], 0, 0
            for i, spec in enumerate(specs):
                sc = SimConfig(calibration_captures=False, **over)
                case = simulate_case(700 + i, module=spec, config=sc)
                ref = build_reference(case.reference_mesh, cfg.reference, cache_dir=cache)
                res = localize(ref, case.points, views=case.views, calibration=case.calibration, config=cfg)
                e = point_errors(res, Truth(case.truth.ids, {"robot": case.truth.robot}), "robot").errors_mm
                if res.ok:
                    ok += 1
                    good += int(np.all(e <= 2.0))
                    errs.append(e)
            allerr = np.concatenate(errs) if errs else np.array([np.nan])
            rows.append([title, label, len(specs), ok, good, float(np.median(allerr)), float(np.max(allerr))])
            print(rows[-1], flush=True)
    text = ["# Robustness sweep (preset B)\n", header,
            f"- {len(specs)} modules per setting (pouch 12 cells, prismatic 8 cells; placement drawn per seed), one "
            "factor varied at a time from the twin's defaults (0.1 mm noise, 1 % flying pixels, 8 views). "
            "The yaw rows fix the module's yaw on the table (the coarse stage sees it as the initial rotation); "
            "the rest of each seed's draw is the same.\n",
            "- reproduce: `.venv/bin/python bench/bench_robustness.py`\n\n",
            md_table(["factor", "setting", "modules", "status ok", "ok and all points within 2 mm",
                      "median error of ok (mm)", "worst error of ok (mm)"], rows)]
    (Path(__file__).parent / "results" / "robustness.md").write_text("".join(text))
    print(text[-1])


if __name__ == "__main__":
    main()
