"""``--only`` (issue 13, item 3): the fine stage on the selected points' region vs the full run.

For every twin case (variants x seeds, modules with a sense connector on one end plate so that
their ends differ, up direction given as a cell that knows how it loads its modules does,
fixture given, preset B) the pipeline runs once in full and once per
selection x margin with ``focus.only`` set (what ``batloc localize --only`` sets). Selections:
``end`` (the 4 support points nearest one end of the stack), ``path`` (the milling path whose
centre is nearest the middle of the stack, ``path:NAME``), ``single`` (the point nearest the
middle). Per run: fine-stage and total seconds, the selected points' errors against the twin's
truth (robot frame; median, P95, max) and against the full run's (the same points), and the
model points the fine stage got.

    .venv/bin/python bench/bench_only.py [--seeds 2] [--first-seed 700] [--variants NAME,...]
                                         [--margins 40] [--quick]

Writes bench/results/only.md and only.json.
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

#: variants the twin accepts with the up direction given (bench/results/variants_connector.md): a
#: vertical pouch stack in jaws, a vertical prismatic stack on a base block, a horizontal prismatic one
DEFAULT_VARIANTS = ("pouch_vertical_jaws_random", "prismatic_vertical_base_block_random",
                    "prismatic_horizontal_jaws_random")


def selections(points, stack_axis) -> dict[str, tuple[str, ...]]:
    """The three selections of the module docstring, as ``focus.only`` names."""
    from batloc.engagement import path_groups

    s = np.asarray(points.xyz, float) @ np.asarray(stack_axis, float)
    mid = float(np.median(s))
    end = tuple(points.ids[i] for i in np.argsort(s)[:4])
    groups = path_groups(points.paths)
    out = {"end": end}
    if groups:
        name = min(groups, key=lambda p: abs(float(np.mean(s[groups[p]])) - mid))
        out["path"] = (f"path:{name}",)
    out["single"] = (points.ids[int(np.argmin(np.abs(s - mid)))],)
    return out


def run(case, ref, cfg, fixture, repeats: int = 1) -> tuple[dict, object]:
    """One localization, ``repeats`` times: the first run's result, the fastest run's times (on a
    shared machine the minimum is the least disturbed)."""
    from batloc.pipeline import localize

    fine, total, wall, cpu, res = [], [], [], [], None
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        r = localize(ref, case.points, views=case.views, calibration=case.calibration, fixture=fixture, config=cfg)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        fine.append(r.timings_s["fine_registration"])
        total.append(r.timings_s["total"])
        res = res or r
    return {"status": res.status, "fine_s": min(fine), "total_s": min(total), "wall_s": min(wall), "cpu_s": min(cpu),
            "focus": res.quality.get("focus")}, res


def errors(res, case, ids) -> tuple[np.ndarray, np.ndarray]:
    """Robot-frame errors against truth and the estimates of the points ``ids`` (K,), (K, 3)."""
    est = res.extras["points_estimated"]
    at = {pid: i for i, pid in enumerate(est.ids)}
    rows = [at[p] for p in ids]
    truth = {pid: i for i, pid in enumerate(case.points.ids)}
    t = case.truth.robot[[truth[p] for p in ids]]
    return np.linalg.norm(est.robot[rows] - t, axis=1), est.robot[rows]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=700)
    ap.add_argument("--variants", default=",".join(DEFAULT_VARIANTS))
    ap.add_argument("--margins", default="40", help="comma-separated focus.margin_mm values (mm)")
    ap.add_argument("--repeats", type=int, default=1, help="runs of each configuration; times: the fastest")
    ap.add_argument("--quick", action="store_true", help="one small case, one margin: a smoke run")
    ap.add_argument("--preset", default="B")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "only"))
    ap.add_argument("--from-json", default=None, help="rewrite the report from a previous run's JSON (no runs)")
    args = ap.parse_args(argv)
    if args.from_json:
        rows = json.loads(Path(args.from_json).read_text())
        Path(args.out).with_suffix(".md").write_text(report(rows, args, argv))
        return 0

    from batloc.config import get_preset, with_reference_up
    from batloc.focus import select_points
    from batloc.pipeline import warm_up
    from batloc.reference import build_reference
    from batloc.sim import SimConfig, simulate_case, split_variant, variant_by_name

    margins = [float(m) for m in args.margins.split(",") if m]
    names = [n for n in args.variants.split(",") if n]
    seeds = range(args.first_seed, args.first_seed + (1 if args.quick else args.seeds))
    if args.quick:
        names = names[:1]
    cache = Path(__file__).parent / "results" / ".cache"
    warm_up()
    rows = []
    for name in names:
        kind, over = split_variant(variant_by_name(name).overrides())
        for seed in seeds:
            sim = SimConfig(calibration_captures=False, connector=True, **({"stride": 8} if args.quick else {}),
                            **over)
            case = simulate_case(seed, None, sim, kind=kind)
            R = np.asarray(case.reference_to_object)[:3, :3]
            cfg = with_reference_up(get_preset(args.preset), tuple(R.T @ np.array([0.0, 0.0, 1.0])))
            ref = build_reference(case.reference_mesh, cfg.reference, cache_dir=cache)
            fixture = case.fixture_mesh
            full, res_full = run(case, ref, cfg, fixture, args.repeats)
            print(f"{name} seed {seed} full: {full['status']} fine {full['fine_s']:.2f} s total "
                  f"{full['total_s']:.2f} s", flush=True)
            for sel_name, only in selections(case.points, ref.stack_axis).items():
                ids = select_points(case.points, only)[0].ids
                e_full, x_full = errors(res_full, case, ids)
                for m in margins:
                    c = cfg.model_copy(update={"focus": cfg.focus.model_copy(update={"only": only, "margin_mm": m})})
                    r, res = run(case, ref, c, fixture, args.repeats)
                    e, x = errors(res, case, ids)
                    d = np.linalg.norm(x - x_full, axis=1)
                    rows.append({"variant": name, "seed": seed, "selection": sel_name, "only": list(only),
                                 "n_selected": len(ids), "margin_mm": m, "full": full, "focus": r,
                                 "err_full_mm": e_full.tolist(), "err_focus_mm": e.tolist(),
                                 "diff_to_full_mm": d.tolist(),
                                 "status_full": [res_full.points.status[res_full.points.ids.index(p)] for p in ids],
                                 "status_focus": list(res.points.status)})
                    print(f"  {sel_name:6s} margin {m:4.0f}: {r['status']:8s} fine {r['fine_s']:.2f} s total "
                          f"{r['total_s']:.2f} s  err max {e.max():.2f} (full {e_full.max():.2f}) mm, "
                          f"vs full max {d.max():.2f} mm  {r['focus']}", flush=True)
    out = Path(args.out)
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    out.with_suffix(".md").write_text(report(rows, args, argv))
    return 0


def _stats(e) -> str:
    e = np.asarray(e, float)
    return f"{np.median(e):.2f} / {np.percentile(e, 95):.2f} / {e.max():.2f}" if len(e) else "-"


def summarize(rows) -> list[list]:
    rows = [r for r in rows if r["full"]["status"] != "rejected"]  # no coordinates to compare
    table = []
    keys = list(dict.fromkeys((r["selection"], r["margin_mm"]) for r in rows))
    for sel, m in keys:
        rs = [r for r in rows if r["selection"] == sel and r["margin_mm"] == m]
        ef = np.concatenate([r["err_full_mm"] for r in rs])
        eo = np.concatenate([r["err_focus_mm"] for r in rs])
        dd = np.concatenate([r["diff_to_full_mm"] for r in rs])
        fine_f = np.median([r["full"]["fine_s"] for r in rs])
        fine_o = np.median([r["focus"]["fine_s"] for r in rs])
        tot_f = np.median([r["full"]["total_s"] for r in rs])
        tot_o = np.median([r["focus"]["total_s"] for r in rs])
        cpu_f = np.median([r["full"].get("cpu_s", np.nan) for r in rs])
        cpu_o = np.median([r["focus"].get("cpu_s", np.nan) for r in rs])
        share = [r["focus"]["focus"]["model_points"] / r["focus"]["focus"]["model_points_whole"] for r in rs
                 if r["focus"]["focus"] and "model_points" in r["focus"]["focus"]]
        same = sum(a == b for r in rs for a, b in zip(r["status_full"], r["status_focus"]))
        ok_f = np.concatenate([np.array(r["err_full_mm"])[np.array(r["status_full"]) == "ok"] for r in rs])
        ok_o = np.concatenate([np.array(r["err_focus_mm"])[np.array(r["status_focus"]) == "ok"] for r in rs])
        whole = [r["focus"]["focus"]["whole_pass_s"] for r in rs if (r["focus"]["focus"] or {}).get("whole_pass_s")]
        table.append([sel, f"{m:g}", str(len(rs)), f"{100 * np.median(share):.0f} %" if share else "whole",
                      f"{fine_f:.2f} -> {fine_o:.2f} ({fine_f / fine_o:.1f}x)",
                      f"{np.median(whole):.2f}" if whole else "-",
                      f"{tot_f:.2f} -> {tot_o:.2f} ({tot_f / tot_o:.1f}x)",
                      f"{cpu_f:.1f} -> {cpu_o:.1f} ({cpu_f / cpu_o:.1f}x)",
                      _stats(ef), _stats(eo), _stats(dd), f"{same}/{len(ef)}",
                      f"{len(ok_f)}: {ok_f.max():.2f}" if len(ok_f) else "0", f"{len(ok_o)}: {ok_o.max():.2f}" if len(ok_o) else "0"])
    return table


def report(rows, args, argv) -> str:
    head = ["selection", "margin mm", "runs", "model share", "fine s full -> only (median)", "of which sparse pass s",
            "total s full -> only (median)", "CPU s of the call full -> only (median)", "error full: median / P95 / max mm",
            "error --only: median / P95 / max mm", "--only vs full: median / P95 / max mm", "same status",
            "ok points full: n: max mm", "ok points --only: n: max mm"]
    given = list(sys.argv[1:] if argv is None else argv)
    if "--from-json" in given:  # the run's own command, not the rewrite's
        i = given.index("--from-json")
        del given[i:i + 2]
    cmd = "PYTHONPATH=src .venv/bin/python bench/bench_only.py " + " ".join(given)
    return "\n".join([
        "# `--only`: the fine stage on the selected points' region (issue 13, item 3)\n", machine_header(),
        f"Reproduce: `{cmd}`\n",
        f"Twin cases: variants {args.variants}; seeds {args.first_seed}..{args.first_seed + args.seeds - 1}; preset "
        f"{args.preset}; fixture given; up direction given (`--reference-up`, as a cell that knows how it loads the "
        "module). Each case runs once in full and once per selection and margin with `focus.only` set. Errors: "
        "robot frame, the selected points only, against the twin's truth (every selected point, whatever its "
        "status); `--only vs full`: distance between the two runs' estimates of the same points. Times: the "
        f"pipeline's own `timings_s`, the fastest of {args.repeats} run(s) (fine = BCPD++ + corrections + contact "
        "check, under `--only` the sparse whole-module pass included; total from the first view); CPU: the process "
        "time of the whole `localize` call (all threads; less disturbed by other processes than wall time). "
        "Selections: `end` = 4 points nearest one end of the stack, `path` = the milling path nearest the middle, "
        "`single` = the point nearest the middle.\n",
        md_table(head, summarize(rows)),
    ]) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
