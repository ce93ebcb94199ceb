"""``--scan`` against ``--views`` on the same twin captures (issue 13): writes bench/results/scan_views.md.

For each seed, ``batloc.sim.simulate_case`` (the ``batloc simulate`` defaults) is written to a
temporary folder and localized twice with preset B and the reference up given: from its
``views/`` and from its ``scan.ply`` (the same captures, merged with the true calibration). Per
run: status, points ok, max and median sigma, median and P95 error against the truth (robot
frame, the estimates of every point), coverage, scan points.

    PYTHONPATH=src python bench/bench_scan_views.py [--seeds 0 1 2]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def run_case(seed: int, tmp: Path) -> list[dict]:
    from batloc import io
    from batloc.config import get_preset, with_reference_up
    from batloc.pipeline import localize
    from batloc.reference import build_reference
    from batloc.sim import simulate_case, write_case

    d = tmp / f"case{seed}"
    case = simulate_case(seed=seed)
    write_case(case, d)
    up = np.asarray(case.reference_to_object)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    cfg = with_reference_up(get_preset("B"), up)
    calib = io.read_calibration(d / "calibration.json")
    _, data = io.read_reference_input(d / "reference.stl")
    ref = build_reference(data, config=cfg.reference, cache_dir=tmp / "cache", object_to_camera=calib.object_to_camera)
    sp = io.read_points(d / "points.csv")
    fix = io.read_mesh(d / "fixture.stl") if (d / "fixture.stl").exists() else None
    vs = io.read_views(d / "views")
    inputs = (("views", dict(views=[(a, vs.load(i)) for i, a in enumerate(vs.angles_deg)])),
              ("scan", dict(scan=io.read_cloud(d / "scan.ply"))))
    rows = []
    for name, kw in inputs:
        r = localize(ref, sp, calibration=calib, fixture=fix, config=cfg, **kw)
        est = r.extras["points_estimated"]
        err = np.linalg.norm(est.robot - case.truth.robot, axis=1)
        q = r.quality
        rows.append(dict(seed=seed, kind=case.module.kind, input=name, status=r.status, ok=q["points_ok"],
                         n=len(sp.ids), max_sigma=q["max_sigma_mm"], med_sigma=float(np.median(est.sigma_mm)),
                         med_err=float(np.median(err)), p95_err=float(np.percentile(err, 95)),
                         coverage=q["coverage"], scan_points=q["scan_points"]))
    return rows


def main(argv=None) -> None:
    from _env import machine_header

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    a = ap.parse_args(argv)
    from batloc.pipeline import warm_up

    warm_up()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in a.seeds:
            rows += run_case(seed, Path(tmp))
    lines = ["# `--scan` against `--views` on the same captures", "", machine_header(), "",
             "`batloc simulate` defaults, preset B, reference up given; errors against the truth in the robot "
             "frame over every point's estimate (mm). See docs/pipeline.md.", "",
             "| seed | kind | input | status | points ok | max sigma | median sigma | median error | P95 error "
             "| coverage | scan points |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['seed']} | {r['kind']} | `--{r['input']}` | {r['status']} | {r['ok']}/{r['n']} | "
                     f"{r['max_sigma']:.3f} | {r['med_sigma']:.3f} | {r['med_err']:.3f} | {r['p95_err']:.3f} | "
                     f"{r['coverage']:.3f} | {r['scan_points']} |")
    out = HERE / "results" / "scan_views.md"
    out.write_text("\n".join(lines) + "\n")
    print(out.read_text())


if __name__ == "__main__":
    main()
