"""The real cell's variants (issue 12): CAD in a random export frame, stacks vertical and
horizontal, fixtures in contact, three module families — each with and without ``--fixture``.

For every variant of :data:`batloc.sim.VARIANTS` and every seed, the pipeline runs as
``batloc localize`` does (reference built from the CAD as exported, no orientation hint, preset
B), with the fixture mesh given, without it, and with the fixture and the up direction given
(``--reference-up``, the exported CAD's true up). Per variant: modules not rejected, points
``ok``, errors of the ``ok`` points against truth (robot frame), the worst ``ok`` point, and how
many ``ok`` points are beyond 2 mm (the number that must be zero).

    .venv/bin/python bench/bench_variants.py [--seeds 3] [--first-seed 100] [--variants NAME,...] [--connector]

Writes bench/results/variants.md and variants.json.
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

TOLERANCE_MM = 2.0


def true_up(case) -> tuple:
    """The exported CAD's direction that points up on the table (what --reference-up would say)."""
    R = np.asarray(case.reference_to_object)[:3, :3]
    return tuple(float(x) for x in R.T @ np.array([0.0, 0.0, 1.0]))


def run_one(case, ref, cfg, with_fixture: bool) -> dict:
    from batloc.pipeline import localize

    fixture = case.fixture_mesh if with_fixture and case.fixture_mesh is not None else None
    t0 = time.perf_counter()
    res = localize(ref, case.points, views=case.views, calibration=case.calibration, fixture=fixture, config=cfg)
    wall = time.perf_counter() - t0
    est = res.extras["points_estimated"]
    err = np.linalg.norm(est.robot - case.truth.robot, axis=1)
    ok = est.ok if res.status != "rejected" else np.zeros(len(err), bool)
    nrm_err = None
    if est.normal_robot is not None:
        cosang = np.clip(np.einsum("ij,ij->i", est.normal_robot, case.truth.normal_robot), -1, 1)
        nrm_err = np.degrees(np.arccos(cosang))
    return {
        "status": res.status, "reasons": list(res.reasons), "wall_s": wall, "total_s": res.timings_s["total"],
        "placement": res.placement.to_dict(), "coarse": res.quality["coarse_chosen"],
        "flip_margin": res.quality["flip_margin"], "contact_regions": res.quality["contact_regions"],
        "n_points": len(err), "n_ok": int(ok.sum()), "errors_ok_mm": err[ok].tolist(),
        "errors_all_mm": err.tolist(), "statuses": list(est.status),
        "normal_err_ok_deg": None if nrm_err is None else nrm_err[ok].tolist(),
        "visible": case.truth.visible.tolist(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=100)
    ap.add_argument("--variants", default="", help="comma-separated names (default: all of VARIANTS)")
    ap.add_argument("--connector", action="store_true",
                    help="modules with a sense connector on one end plate (default: the twin's own design, "
                         "symmetric when the cell count is odd)")
    ap.add_argument("--preset", default="B")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "variants"))
    args = ap.parse_args(argv)

    from batloc.config import get_preset, with_reference_up
    from batloc.pipeline import warm_up
    from batloc.reference import build_reference
    from batloc.sim import VARIANTS, SimConfig, simulate_case, split_variant, variant_by_name

    variants = [variant_by_name(n) for n in args.variants.split(",") if n] or list(VARIANTS)
    cfg = get_preset(args.preset)
    cache = Path(__file__).parent / "results" / ".cache"
    warm_up()
    rows = []
    for v in variants:
        kind, over = split_variant(v.overrides())
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            case = simulate_case(seed, None, SimConfig(calibration_captures=False, connector=args.connector or None, **over), kind=kind)
            V, F = case.reference_mesh
            ref = build_reference((V, F), cfg.reference, cache_dir=cache)
            hinted = with_reference_up(cfg, true_up(case))
            ref_h = build_reference((V, F), hinted.reference, cache_dir=cache)
            for with_fixture, hint in ((True, False), (False, False), (True, True)):
                r = run_one(case, ref_h if hint else ref, hinted if hint else cfg, with_fixture)
                r.update(variant=v.name, seed=seed, fixture_given=with_fixture, hint=hint,
                         stack_change_mm=float(case.deformation.stack_length_change_mm))
                rows.append(r)
                eo = np.array(r["errors_ok_mm"])
                print(f"{v.name:45s} seed {seed} fixture {'given' if with_fixture else 'no   '} "
                      f"{'up given' if hint else 'found   '}: {r['status']:8s} "
                      f"ok {r['n_ok']:3d}/{r['n_points']:3d}  ok max {eo.max() if len(eo) else float('nan'):5.2f} mm "
                      f"{r['wall_s']:.1f} s  {r['coarse']} {'; '.join(r['reasons'])[:100]}", flush=True)
    out = Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    out.with_suffix(".md").write_text(report(rows, args))
    return 0


def summarize(rows) -> list[list]:
    table = []
    names = list(dict.fromkeys(r["variant"] for r in rows))
    for name in names:
        for given, hint in ((True, False), (False, False), (True, True)):
            rs = [r for r in rows if r["variant"] == name and r["fixture_given"] == given and r["hint"] == hint]
            if not rs:
                continue
            e = np.concatenate([r["errors_ok_mm"] for r in rs]) if any(r["errors_ok_mm"] for r in rs) else np.zeros(0)
            n_pts = sum(r["n_points"] for r in rs)
            n_ok = sum(r["n_ok"] for r in rs)
            nrm = [x for r in rs if r["normal_err_ok_deg"] for x in r["normal_err_ok_deg"]]
            table.append([
                name, "given" if given else "no", "given" if hint else "found",
                f"{sum(r['status'] != 'rejected' for r in rs)}/{len(rs)}",
                f"{n_ok}/{n_pts} ({100.0 * n_ok / max(n_pts, 1):.0f} %)",
                f"{np.median(e):.2f}" if len(e) else "-", f"{np.percentile(e, 95):.2f}" if len(e) else "-",
                f"{e.max():.2f}" if len(e) else "-", str(int((e > TOLERANCE_MM).sum())),
                f"{np.median(nrm):.1f} / {np.percentile(nrm, 95):.1f}" if nrm else "-",
                f"{np.median([r['total_s'] for r in rs]):.2f}",
            ])
    return table


def report(rows, args) -> str:
    head = ["variant", "--fixture", "up", "not rejected", "points ok", "ok median mm", "ok P95 mm", "ok max mm",
            f"ok > {TOLERANCE_MM:g} mm", "normal err median / P95 deg", "median s"]
    e = np.concatenate([r["errors_ok_mm"] for r in rows if r["errors_ok_mm"]] or [np.zeros(0)])
    lines = [
        "# The real cell's variants (issue 12)\n", machine_header(),
        f"Modules {'with a sense connector on one end plate' if args.connector else 'as the twin builds them (no connector: an odd cell count looks the same turned over)'}. "
        f"Preset {args.preset}, seeds {args.first_seed}..{args.first_seed + args.seeds - 1} per variant, no "
        "config file; each case run with its fixture mesh given (`--fixture`) and without, with the placement found "
        "(no hint), and once more with the fixture and the up direction given (`--reference-up`). "
        "CAD exported in a random frame unless the variant says canonical. Errors: robot frame, against the "
        "twin's truth, over the points the result calls `ok` (a rejected module has none).\n",
        md_table(head, summarize(rows)),
        f"\nAll variants: {sum(r['status'] != 'rejected' for r in rows)}/{len(rows)} runs not rejected; "
        f"{int((e > TOLERANCE_MM).sum())} `ok` points beyond {TOLERANCE_MM:g} mm of {len(e)}"
        + (f" (median {np.median(e):.2f}, P95 {np.percentile(e, 95):.2f}, max {e.max():.2f} mm)." if len(e) else "."),
        "\nRejected runs and their reasons:\n",
    ]
    for r in rows:
        if r["status"] == "rejected":
            lines.append(f"- {r['variant']} seed {r['seed']} fixture {'given' if r['fixture_given'] else 'no'}, "
                         f"up {'given' if r['hint'] else 'found'}: "
                         + " ".join(r["reasons"]))
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
