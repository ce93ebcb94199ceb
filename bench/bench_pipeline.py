"""Table 2 of the paper, reproduced on the digital twin: presets A/B/C on simulated modules.

For each case (pouch and prismatic, random yaw, stack change >= 1 cm) the whole pipeline runs
from the 8 raw views (~185k points each) with each preset; per-stage compute times and the
support-point error against truth are recorded. File reading and the reference model (made
once per module type, offline) are not in the times, as in the paper.

    .venv/bin/python bench/bench_pipeline.py [--per-kind 5] [--presets A,B,C]

Writes bench/results/table2.md (and table2.json with every number).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _env import machine_header, md_table  # noqa: E402

PAPER = {"A": (6.05, 2.1), "B": (8.82, 1.54), "C": (14.01, 1.35)}  # total s (8-core Ryzen 7 3800X), error mm
STAGES = ("preprocessing", "merging", "coarse_registration", "fine_registration", "total")


def draw_case(seed: int, kind: str, target_mm: float, band=(10.0, 20.0)):
    """A twin case whose stack changes by ``band`` mm: the swelling bias is set from the drawn module
    so the expected change is ``target_mm``; a draw outside the band is redrawn (next sub-seed)."""
    from batloc.sim import ModuleSpec, SimConfig, simulate_case

    for k in range(6):
        spec = ModuleSpec.draw(np.random.default_rng([seed, k]), kind)
        stack = spec.n_cells * spec.cell_thickness_mm
        cfg = SimConfig(calibration_captures=False)
        bias = float(np.clip(target_mm / (stack * cfg.thickness_tolerance), -0.9, 0.9))
        case = simulate_case(seed * 10 + k, module=spec,
                             config=cfg.model_copy(update={"swelling_bias": bias}))
        if band[0] <= abs(case.params["stack_length_change_mm"]) <= band[1]:
            return case
    return case


def run_case(seed: int, kind: str, presets, target_mm: float, cache: Path):
    from batloc.evaluate import Truth, point_errors
    from batloc.pipeline import localize
    from batloc.reference import build_reference

    case = draw_case(seed, kind, target_mm)
    truth = Truth(case.truth.ids, {"camera": case.truth.camera, "robot": case.truth.robot})
    rows = []
    for p in presets:
        from batloc.config import get_preset, with_reference_up

        cfg = get_preset(p)
        # the up direction given, as a cell that knows how it loads the module (the twin's modules
        # are nearly symmetric upside down: without it they are refused as ambiguous, variants.md)
        cfg = with_reference_up(cfg, np.asarray(case.reference_to_object)[:3, :3].T @ [0.0, 0.0, 1.0])
        ref = build_reference(case.reference_mesh, cfg.reference, cache_dir=cache)
        res = localize(ref, case.points, views=case.views, calibration=case.calibration, config=cfg)
        e = point_errors(res, truth, "robot", estimated=True).errors_mm  # all points, to diagnose refusals too
        okm = res.points.ok if res.status != "rejected" else np.zeros(len(e), bool)
        rows.append({
            "n_ok": int(okm.sum()), "ok_max_mm": float(e[okm].max()) if okm.any() else float("nan"),
            "seed": seed, "kind": kind, "preset": p, "status": res.status, "reasons": list(res.reasons),
            "stack_change_mm": float(case.params["stack_length_change_mm"]),
            "raw_points_per_view": float(np.mean([len(c) for _, c in case.views])),
            "merged_points": int(res.quality["scan_points"]),
            "timings": {k: float(res.timings_s.get(k, 0.0)) for k in STAGES},
            "median_mm": float(np.median(e)), "p95_mm": float(np.percentile(e, 95)), "max_mm": float(e.max()),
            "mean_sigma_mm": float(np.mean(res.points.sigma_mm)),
            "sigma_coverage_2s": float(np.mean(e <= 2.8 * res.points.sigma_mm)),
        })
        print(f"{kind:9s} seed {seed} {p}: {res.status:8s} total {rows[-1]['timings']['total']:.2f} s, "
              f"median {rows[-1]['median_mm']:.2f} P95 {rows[-1]['p95_mm']:.2f} max {rows[-1]['max_mm']:.2f} mm",
              flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-kind", type=int, default=5)
    ap.add_argument("--presets", default="A,B,C")
    ap.add_argument("--stack-change", type=float, default=14.0,
                    help="expected stack length change (mm); cases outside 10-20 mm are redrawn")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "table2.md"))
    a = ap.parse_args(argv)
    presets = a.presets.split(",")
    header = machine_header()
    cache = Path(a.out).parent / ".cache"
    rows = []
    t0 = time.perf_counter()
    for kind in ("pouch", "prismatic"):
        for seed in range(a.per_kind):
            rows += run_case(100 + seed, kind, presets, a.stack_change, cache)
    wall = time.perf_counter() - t0

    summary = []
    for p in presets:
        rs = [r for r in rows if r["preset"] == p]
        med = lambda k: float(np.median([r["timings"][k] for r in rs]))  # noqa: E731
        summary.append([p, f"{sum(r['status'] == 'ok' for r in rs)}/{sum(r['status'] != 'rejected' for r in rs)}/"
                           f"{len(rs)}"] + [med(k) for k in STAGES] + [
            float(np.median([r["median_mm"] for r in rs])), float(np.median([r["p95_mm"] for r in rs])),
            float(np.max([r["max_mm"] for r in rs])),
            float(np.mean([r["sigma_coverage_2s"] for r in rs])), PAPER[p][0], PAPER[p][1]])
    per_case = [[r["kind"], r["seed"], r["preset"], r["status"], f"{r['stack_change_mm']:.1f}", r["merged_points"]]
                + [r["timings"][k] for k in STAGES] + [r["median_mm"], r["p95_mm"], r["max_mm"], r["mean_sigma_mm"]]
                for r in rows]
    text = ["# Table 2 reproduction: presets A/B/C on the digital twin\n", header,
            f"- cases: {a.per_kind} pouch + {a.per_kind} prismatic modules, random yaw and offset, cells "
            f"within +-15 % swelling toward a {a.stack_change:.0f} mm stack change (actual {min(r['stack_change_mm'] for r in rows):.1f} to "
            f"{max(r['stack_change_mm'] for r in rows):.1f} mm), 8 views of "
            f"~{np.mean([r['raw_points_per_view'] for r in rows]) / 1000:.0f}k raw points each\n",
            "- errors: support points against truth in the robot frame, all points of each module; times are "
            "compute only (no file reading; the reference is made once per module type), medians over cases\n",
            f"- reproduce: `.venv/bin/python bench/bench_pipeline.py --per-kind {a.per_kind}` ({wall / 60:.1f} min)\n",
            "\n## Summary (medians over cases)\n",
            md_table(["preset", "ok / not rejected / cases", "preprocessing s", "merging s", "coarse s", "fine s", "total s",
                      "median mm", "P95 mm", "max mm (worst case)", "errors within 2.8 sigma",
                      "paper total s (8 cores)", "paper error mm"],
                     summary),
            f"\n`ok` points beyond 2 mm: {sum(int(np.sum(np.array([r['ok_max_mm']]) > 2.0)) for r in rows)} cases "
            "have one. The up direction is given (`--reference-up`, as a cell that knows how it loads the "
            "module): the twin's modules are nearly symmetric upside down (bench/results/variants.md).\n",
            "\n`errors within 2.8 sigma`: fraction of support points whose 3D error is inside 2.8 reported sigmas "
            "(95 % if the reported per-coordinate sigma were exact); the uncertainty model was fitted on other "
            "seeds (batloc.uncertainty).\n",
            "\n## Every case\n",
            md_table(["kind", "seed", "preset", "status", "stack change mm", "merged pts", "prep s", "merge s",
                      "coarse s", "fine s", "total s", "median mm", "P95 mm", "max mm", "mean sigma mm"], per_case)]
    Path(a.out).write_text("".join(text))
    Path(a.out).with_suffix(".json").write_text(json.dumps(rows, indent=1))
    print("".join(text[-3:-2]))


if __name__ == "__main__":
    main()
