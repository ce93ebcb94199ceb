"""Fault campaign (issue 8): does batloc give a correct answer or say clearly that it cannot?

Random simulated cases — module type, deformation (stack change up to ~2 cm), yaw, depth noise
up to 3x nominal, 1-5 % flying pixels, missing views — with deliberately wrong inputs mixed in
(a reference of another module type, a scan of the turntable only, a one-sided partial scan, a
wrong turntable calibration). Each run is classified:

- correct: status ok and every support point within 2 mm of truth (robot frame);
- partial: status partial (exit 4) and every `ok` point within 2 mm (the others flagged);
- rejected: status rejected (exit 3) or refused as bad input (exit 2);
- silently wrong: some point the result calls `ok` more than 2 mm off. The goal is zero.

Half the cases are the real cell's variants (issue 12): clamp jaws in contact, a base block or
pallet, no fixture; the CAD in a random export frame; a quarter of those with the stack
horizontal. The fixture mesh is given (``--fixture``) in half of the cases that have one. The up
direction is given (``--reference-up``) as a cell that knows how it loads its modules: without
it the twin's near-symmetric modules are refused as ambiguous (bench/results/variants.md).

A plant has a few module types, each with its CAD reference made once: the campaign draws from
four module types so the references are cached, as in production.

    .venv/bin/python bench/fault_campaign.py [--cases 200] [--preset B]

Writes bench/results/fault_campaign.md and .json.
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

TOL_MM = 2.0
BAD_KINDS = ("wrong_module", "turntable_only", "partial_scan", "wrong_calibration")


def module_types():
    from batloc.sim import ModuleSpec

    return [ModuleSpec.pouch(12), ModuleSpec.pouch(10, cell_width_mm=280.0),
            ModuleSpec.prismatic(8), ModuleSpec.prismatic(6, cell_width_mm=140.0)]


def draw_case(i: int, rng: np.random.Generator, bad_fraction: float, seed_offset: int = 0):
    from batloc.sim import SimConfig

    types = module_types()
    mt = int(rng.integers(len(types)))
    cfg = SimConfig(
        calibration_captures=False,
        swelling_bias=float(rng.uniform(-0.2, 0.9)),
        depth_noise_mm=float(0.1 * rng.uniform(1.0, 3.0)),
        flying_pixel_fraction=float(rng.uniform(0.01, 0.05)),
    )
    n_missing = int(rng.choice([0, 0, 0, 1, 2]))
    bad = str(rng.choice(BAD_KINDS)) if rng.random() < bad_fraction else "none"
    given_fixture = False
    if rng.random() < 0.5:  # a real cell's variant
        from batloc.sim._variants import FIXTURES

        cfg = cfg.model_copy(update={
            "fixture": str(rng.choice(FIXTURES)), "export_frame": str(rng.choice(["canonical", "random"])),
            "orientation": "horizontal" if rng.random() < 0.25 else "vertical"})
        given_fixture = bool(rng.random() < 0.5)
    return {"index": i, "module_type": mt, "config": cfg, "missing_views": n_missing, "bad": bad,
            "seed": 1000 + i + seed_offset, "fixture_given": given_fixture}


def run_one(spec: dict, preset: str, cache: Path, rng: np.random.Generator) -> dict:
    from batloc.config import get_preset, with_reference_up
    from batloc.errors import InputError
    from batloc.evaluate import Truth, point_errors
    from batloc.io import Calibration
    from batloc.pipeline import localize
    from batloc.reference import build_reference
    from batloc.sim import simulate_case
    from batloc.transforms import make_transform

    types = module_types()
    case = simulate_case(spec["seed"], module=types[spec["module_type"]], config=spec["config"])
    cfg = get_preset(preset)
    cfg = with_reference_up(cfg, np.asarray(case.reference_to_object)[:3, :3].T @ [0.0, 0.0, 1.0])
    ref_type = spec["module_type"]
    if spec["bad"] == "wrong_module":
        ref_type = (ref_type + 1 + int(rng.integers(len(types) - 1))) % len(types)
        from batloc.sim import SimConfig, simulate_case as _sim

        other = _sim(0, module=types[ref_type], config=SimConfig(calibration_captures=False, stride=8))
        ref_mesh, pts = other.reference_mesh, other.points
    else:
        ref_mesh, pts = case.reference_mesh, case.points
    ref = build_reference(ref_mesh, cfg.reference, cache_dir=cache)
    views = list(case.views)
    keep = np.sort(rng.choice(len(views), size=len(views) - spec["missing_views"], replace=False))
    views = [views[k] for k in keep]
    calib = case.calibration
    if spec["bad"] == "turntable_only":
        masks = [case.view_is_module[k] for k in keep]
        views = [(a, c.subset(~m)) for (a, c), m in zip(views, masks)]
    elif spec["bad"] == "partial_scan":
        views = views[:2]
    elif spec["bad"] == "wrong_calibration":
        from scipy.spatial.transform import Rotation

        d = make_transform(Rotation.from_rotvec(np.deg2rad(2.0) * np.array([1.0, 0.0, 0.0])).as_matrix(),
                           [0.0, 5.0, 0.0])
        calib = Calibration(calib.camera_to_robot, calib.object_to_camera @ d)
    out = {k: v for k, v in spec.items() if k != "config"}
    c = spec["config"]
    out.update(noise_mm=c.depth_noise_mm, flying=c.flying_pixel_fraction,
               stack_change_mm=float(case.params["stack_length_change_mm"]), n_views=len(views),
               variant=f"{c.orientation}/{c.fixture}/{c.export_frame}")
    fixture = case.fixture_mesh if spec.get("fixture_given") else None
    t0 = time.perf_counter()
    try:
        res = localize(ref, pts, views=views, calibration=calib, config=cfg, fixture=fixture)
    except InputError as e:
        out.update(outcome="refused", status="input_error", reasons=[str(e)], time_s=time.perf_counter() - t0)
        return out
    out["time_s"] = time.perf_counter() - t0
    out["status"], out["reasons"] = res.status, list(res.reasons)
    out["quality"] = {k: v for k, v in res.quality.items() if isinstance(v, (int, float)) and v is not None}
    out["tripped"] = [k for k, v in res.quality["gates"].items() if not v["ok"]]
    if spec["bad"] == "wrong_module":
        err = np.full(len(pts), np.inf)  # no answer can be right for a reference of another module
    else:
        err = point_errors(res, Truth(case.truth.ids, {"robot": case.truth.robot}), "robot",
                           estimated=True).errors_mm
    ok = res.points.ok if res.status != "rejected" else np.zeros(len(err), bool)
    out["n_ok"], out["n_points"] = int(ok.sum()), int(len(err))
    out["max_err_mm"] = float(np.max(err[ok])) if ok.any() else float("nan")
    out["median_err_mm"] = float(np.median(err[ok])) if ok.any() else float("nan")
    if res.status == "rejected":
        out["outcome"] = "rejected"
    elif np.any(err[ok] > TOL_MM):
        out["outcome"] = "silently_wrong"
    else:
        out["outcome"] = "correct" if res.status == "ok" else "partial"
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--preset", default="B")
    ap.add_argument("--bad-fraction", type=float, default=0.2)
    ap.add_argument("--seed", type=int, default=2026, help="draw of the cases (2026: the tuning set; "
                    "any other: a held-out set)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "fault_campaign.md"))
    a = ap.parse_args(argv)
    header = machine_header()
    rng = np.random.default_rng(a.seed)
    cache = Path(a.out).parent / ".cache"
    rows = []
    t0 = time.perf_counter()
    for i in range(a.cases):
        spec = draw_case(i, rng, a.bad_fraction, 0 if a.seed == 2026 else 100_000 * (a.seed - 2025))
        r = run_one(spec, a.preset, cache, np.random.default_rng(i))
        rows.append(r)
        print(f"{i:4d} {r['bad']:17s} views {r['n_views']} noise {r['noise_mm']:.2f} -> {r['outcome']:14s} "
              f"max {r.get('max_err_mm', float('nan')):.2f} mm {'; '.join(r['reasons'])[:110]}", flush=True)
    wall = time.perf_counter() - t0

    def count(sel, outcome):
        return sum(1 for r in rows if sel(r) and r["outcome"] == outcome)

    good = lambda r: r["bad"] == "none"  # noqa: E731
    bad = lambda r: r["bad"] != "none"  # noqa: E731
    n_good, n_bad = sum(map(good, rows)), sum(map(bad, rows))
    table = [["good inputs", n_good, count(good, "correct"), count(good, "partial"),
              count(good, "rejected") + count(good, "refused"), count(good, "silently_wrong")],
             ["wrong inputs", n_bad, count(bad, "correct"), count(bad, "partial"),
              count(bad, "rejected") + count(bad, "refused"), count(bad, "silently_wrong")]]
    variants = sorted({r["variant"] for r in rows})
    by_variant = [[v, sum(good(r) and r["variant"] == v for r in rows)]
                  + [sum(good(r) and r["variant"] == v and r["outcome"] == o for r in rows)
                     for o in ("correct", "partial", "rejected", "silently_wrong")] for v in variants]
    ok_points = sum(r.get("n_ok", 0) for r in rows if good(r))
    all_points = sum(r.get("n_points", 0) for r in rows if good(r) and r["outcome"] != "refused")
    by_bad = [[k, sum(r["bad"] == k for r in rows), sum(r["bad"] == k and r["outcome"] in ("rejected", "refused")
                                                        for r in rows),
               sum(r["bad"] == k and r["outcome"] == "silently_wrong" for r in rows)] for k in BAD_KINDS]
    reasons: dict = {}
    for r in rows:
        if good(r) and r["outcome"] in ("rejected", "refused"):
            for key in r.get("tripped") or ["refused: " + r["reasons"][0][:60]]:
                reasons[key] = reasons.get(key, 0) + 1
    wrong = [[r["index"], r["bad"], r["module_type"], r["n_views"], f"{r['noise_mm']:.2f}", f"{r['max_err_mm']:.2f}"]
             for r in rows if r["outcome"] == "silently_wrong"]
    text = ["# Fault campaign\n", header,
            f"- {a.cases} cases, preset {a.preset}, {a.bad_fraction:.0%} with deliberately wrong inputs; "
            f"tolerance {TOL_MM} mm on every support point (robot frame); wall {wall / 60:.1f} min\n",
            f"- draw seed {a.seed}" + (" (the set the corrections were tuned on)" if a.seed == 2026 else
                                       " (held out: not used for any tuning)") + "\n",
            f"- reproduce: `.venv/bin/python bench/fault_campaign.py --cases {a.cases} --preset {a.preset} "
            f"--seed {a.seed}" + (f" --out {a.out}" if a.out != ap.get_default("out") else "") + "`\n",
            "\n## Outcomes\n",
            md_table(["inputs", "cases", "correct", "partial", "rejected or refused", "silently wrong"], table),
            f"\nRejection rate on good inputs: {(count(good, 'rejected') + count(good, 'refused')) / max(n_good, 1):.1%}; "
            f"points `ok` on good inputs: {ok_points} of {all_points}\n",
            "\n## Good inputs by variant (orientation / fixture / CAD frame)\n",
            md_table(["variant", "cases", "correct", "partial", "rejected", "silently wrong"], by_variant),
            "\n## Wrong inputs by kind\n", md_table(["kind", "cases", "rejected or refused", "silently wrong"], by_bad),
            "\n## Why good inputs were rejected (gates tripped; a case may trip several)\n",
            md_table(["gate", "cases"], sorted(([k, v] for k, v in reasons.items()), key=lambda x: -x[1])),
            "\n## Silently wrong cases\n",
            md_table(["case", "bad input", "module type", "views", "noise mm", "max error mm"], wrong) if wrong
            else "None.\n"]
    Path(a.out).write_text("".join(text))
    Path(a.out).with_suffix(".json").write_text(json.dumps(rows, indent=1, default=str))
    print("".join(text[4:6]))


if __name__ == "__main__":
    main()
