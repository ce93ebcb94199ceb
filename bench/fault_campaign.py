"""Fault campaign (issues 8, 16): does batloc give a correct answer or say clearly that it cannot?

A thin caller of :func:`batloc.campaign.run_campaign` (the case distribution, the scoring and the
verdicts live there; docs/campaign.md): runs the campaign on Dask, one record a line in
``OUT.jsonl`` beside the report, then writes the report ``OUT`` (markdown) from the records.
The JSON-lines file replaces the earlier reports' ``.json`` list. Rerunning resumes: only the
cases missing from ``OUT.jsonl`` run, so after ``batloc campaign --out OUT.jsonl ...`` this
script with the same cases, seed and preset just writes the report.

Cases are drawn by ``batloc.campaign.draw_case(seed, index)`` (since issue 16); the reports made
before drew sequentially from one stream, so no seed's draw of this scheme was used for tuning.

    .venv/bin/python bench/fault_campaign.py [--cases 200] [--seed 2030] [--preset B] [--workers K | --scheduler ADDR]

Writes bench/results/fault_campaign.md and .jsonl.
"""
from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _env import machine_header, md_table  # noqa: E402

SHOWN = ("correct", "partial", "rejected", "silently_wrong")
BAD = ("wrong_input_rejected", "wrong_input_accepted", "silently_wrong")


def report(records: list[dict], a, summary, header: str) -> str:
    """The campaign's markdown report from its records."""
    from batloc.campaign import BAD_KINDS, TOL_MM, VERDICTS

    good = [r for r in records if r["bad_input"] == "none"]
    bad = [r for r in records if r["bad_input"] != "none"]

    def counts(rows, verdicts):
        c = Counter(r["verdict"] for r in rows)
        return [len(rows)] + [c[v] for v in verdicts]

    by_variant = [[v, *counts([r for r in good if r["variant"] == v], SHOWN + ("error",))]
                  for v in sorted({r["variant"] for r in good})]
    by_kind = [[k, *counts([r for r in bad if r["bad_input"] == k], BAD + ("error",))] for k in BAD_KINDS]
    gates = Counter(g for r in good if r["verdict"] == "rejected"
                    for g in (r.get("tripped") or ["refused: " + r["reasons"][0][:60]]))
    withheld = Counter(s for r in good if r["verdict"] == "partial"
                       for s, ok in zip(r["point_status"], r["point_ok"]) if not ok)
    wrong = []
    for r in records:
        if r["verdict"] == "silently_wrong":
            bad_pts = [(e if e is not None else float("inf"), pid) for pid, e, ok
                       in zip(r["point_ids"], r["errors_mm"], r["point_ok"]) if ok and not (e is not None and e <= TOL_MM)]
            e, pid = max(bad_pts)
            wrong.append([r["index"], r["variant"], r["bad_input"], r["n_views"], f"{r['depth_noise_mm']:.2f}",
                          pid, f"{e:.2f}", len(bad_pts)])
    errors = [[r["index"], r["variant"], r.get("error", "")[:100]] for r in records if r["verdict"] == "error"]
    families = _families(good)
    refused_right = _refused_correct_fits(good)
    gate_vals = _gate_values(good)
    n_good = max(len(good), 1)
    ok_pts = sum(r.get("n_ok", 0) for r in good)
    all_pts = sum(r.get("n_points", 0) for r in good)
    tally = Counter(r["verdict"] for r in records)
    reproduce = (f"`.venv/bin/python bench/fault_campaign.py --cases {a.cases} --preset {a.preset} --seed {a.seed}"
                 + (" --find-up" if a.find_up else "")
                 + (f" --bad-fraction {a.bad_fraction}" if a.bad_fraction != 0.2 else "")
                 + (f" --cylindrical-fraction {a.cylindrical_fraction}" if a.cylindrical_fraction != 0.15 else "")
                 + (f" --design-fraction {a.design_fraction}" if a.design_fraction != 0.3 else "")
                 + (f" --out {a.out}" if a.out != DEFAULT_OUT else "") + "`")
    text = ["# Fault campaign\n", header,
            f"- {len(records)} cases, preset {a.preset}, {a.bad_fraction:.0%} drawn with a deliberately wrong input; "
            f"tolerance {TOL_MM} mm on every support point the result calls ok (robot frame)\n",
            f"- the up direction {'found by the pipeline (no --reference-up)' if a.find_up else 'given (--reference-up)'}\n",
            f"- campaign seed {a.seed}; cases drawn by `batloc.campaign.draw_case(seed, index)`; records: "
            f"`{Path(a.out).with_suffix('.jsonl').name}` (one case a line, docs/campaign.md)\n",
            f"- {summary.n_run} cases run now in {summary.wall_s / 60:.1f} min"
            + (f" ({summary.n_run / (summary.wall_s / 60):.1f} cases/min" if summary.n_run else " (")
            + (f", {a.workers} local workers)" if a.workers else f", {a.scheduler})" if a.scheduler
               else ", a local worker per core)")
            + f"; {summary.n_resumed} were in the records already\n",
            f"- reproduce: {reproduce}\n",
            "\n## Verdicts\n",
            md_table(["verdict", "cases"], [[v, tally[v]] for v in VERDICTS]),
            f"\nGood inputs: {len(good)}; rejected {sum(r['verdict'] == 'rejected' for r in good) / n_good:.1%}, "
            f"partial {sum(r['verdict'] == 'partial' for r in good) / n_good:.1%}; "
            f"points ok on good inputs: {ok_pts} of {all_pts}\n",
            "\n## Good inputs by module family and orientation\n",
            "Not rejected: `ok` or `partial`. Errors over the points each result calls `ok`; "
            "\"8 views\": the share of points `ok` on the cases with all views.\n\n",
            md_table(["family", "cases", "not rejected", "points ok", "points ok, 8 views", "median ok error mm",
                      "P95 ok error mm", "max ok error mm"], families),
            "\n## By module: the plant's module types and the designs drawn per case\n",
            "Drawn designs are pouch or prismatic with any cell count the twin draws; with an odd count the "
            "twin's designs look the same upside down but for a few features (refused as ambiguous without "
            "--reference-up: docs/conventions.md). \"ambiguous\": good inputs rejected with the flip margin "
            "among their gates.\n\n",
            md_table(["module", "cases", "good inputs", "good not rejected", "ambiguous", "silently wrong",
                      "median ok error mm", "P95 ok error mm", "max ok error mm"], _modules(records)),
            "\n## Good inputs by what the cell lets the pipeline know\n",
            "Where the good inputs' rejections come from. \"odd-count design\": a drawn design with an odd cell "
            "count (it looks the same upside down but for a few features). Horizontal modules of the plant's types "
            "show their cameras a near-symmetric face too (their rival: lying on the other side). Fixture: "
            "\"clear\" (none, or posts that stand off the module), \"touching, declared\" (base block, jaws or "
            "pallet given with --fixture), \"touching, undeclared\" (the same, not given). Ambiguous: rejected "
            "with the flip margin among the gates.\n\n",
            md_table(["design", "orientation", "fixture", "good inputs", "rejected", "rejected share", "ambiguous",
                      "partial", "median ok error mm", "max ok error mm"], _conditions(good)),
            "\n## Good inputs by variant (kind_orientation_fixture_frame)\n",
            md_table(["variant", "cases", *SHOWN, "error"], by_variant),
            "\n## Wrong inputs by kind\n", md_table(["kind", "cases", *BAD, "error"], by_kind),
            "\n## Why good inputs were rejected (gates tripped; a case may trip several)\n",
            md_table(["gate", "cases"], [[k, v] for k, v in gates.most_common()]) if gates else "None.\n",
            "\n## Rejected good inputs that were fitted correctly (every point within tolerance)\n",
            refused_right,
            "\n## Rejected good inputs, case by case\n",
            _rejected_cases(good),
            "\n## Gate values on good inputs that were fitted correctly (all points within tolerance)\n",
            md_table(["gate", "cases", "median", "max", "limit"], gate_vals) if gate_vals else "None recorded.\n",
            "\n## Points withheld on partial good inputs (by point status)\n",
            md_table(["status", "points"], [[k, v] for k, v in withheld.most_common()]) if withheld else "None.\n",
            "\n## Silently wrong cases\n",
            md_table(["case", "variant", "bad input", "views", "noise mm", "worst point", "its error mm",
                      "ok points > tol"], wrong) if wrong else "None.\n",
            "\n## Errors\n", md_table(["case", "variant", "message"], errors) if errors else "None.\n"]
    return "".join(text)


def _pct(x: float) -> str:
    return f"{x:.1%}"


def _families(good: list[dict]) -> list[list]:
    import numpy as np

    rows = []
    for key in sorted({(r["kind"], r["orientation"]) for r in good}):
        rs = [r for r in good if (r["kind"], r["orientation"]) == key]
        acc = [r for r in rs if r["verdict"] != "rejected"]
        full = [r for r in rs if r.get("n_views") == 8]  # rejected ones included (none of their points ok)
        ok_e = np.array([e for r in acc for e, ok in zip(r["errors_mm"], r["point_ok"]) if ok and e is not None])
        n_pts = sum(r["n_points"] for r in rs)
        rows.append([f"{key[0]} {key[1]}", len(rs), _pct(len(acc) / len(rs)),
                     _pct(sum(r["n_ok"] for r in rs) / max(n_pts, 1)),
                     _pct(sum(r["n_ok"] for r in full) / max(sum(r["n_points"] for r in full), 1)) if full else "-",
                     *([f"{np.median(ok_e):.2f}", f"{np.percentile(ok_e, 95):.2f}", f"{ok_e.max():.2f}"]
                       if len(ok_e) else ["-", "-", "-"])])
    return rows


def _module_group(r: dict) -> str:
    """A record's module for the report: the plant module type's name, or a drawn design by kind
    and cell-count parity (the twin's odd-count designs look the same upside down)."""
    import re

    m = re.fullmatch(r"drawn_([a-z]+?)(\d+)", str(r.get("module", "")))
    if m is None:
        return str(r.get("module", "?"))
    return f"drawn {m.group(1)}, {'odd' if int(m.group(2)) % 2 else 'even'} cell count"


def _modules(records: list[dict]) -> list[list]:
    """Per module group (:func:`_module_group`): good inputs, their verdicts and ``ok`` errors, and
    the silently wrong cases of any input."""
    import numpy as np

    rows = []
    for g in sorted({_module_group(r) for r in records}):
        rs = [r for r in records if _module_group(r) == g]
        good = [r for r in rs if r["bad_input"] == "none"]
        acc = [r for r in good if r["verdict"] not in ("rejected", "error")]
        ok_e = np.array([e for r in acc for e, ok in zip(r["errors_mm"], r["point_ok"]) if ok and e is not None])
        amb = sum(r["verdict"] == "rejected" and "flip_margin" in (r.get("tripped") or []) for r in good)
        rows.append([g, len(rs), len(good), _pct(len(acc) / len(good)) if good else "-", amb,
                     sum(r["verdict"] == "silently_wrong" for r in rs),
                     *([f"{np.median(ok_e):.2f}", f"{np.percentile(ok_e, 95):.2f}", f"{ok_e.max():.2f}"]
                       if len(ok_e) else ["-", "-", "-"])])
    return rows


TOUCHING = ("base_block", "jaws", "pallet_jaws")


def _condition(r: dict) -> tuple[str, str, str]:
    """A good input's design symmetry, orientation and fixture knowledge (:func:`_conditions`)."""
    odd = _module_group(r).endswith("odd cell count")
    fixture = ("clear" if r.get("fixture") not in TOUCHING else
               "touching, declared" if r.get("fixture_given") else "touching, undeclared")
    return ("odd-count design" if odd else "plant type or even-count design", str(r.get("orientation", "?")), fixture)


def _conditions(good: list[dict]) -> list[list]:
    """Good inputs per :func:`_condition`: how many were rejected (and as ambiguous), partial, and
    the ``ok`` errors of those not rejected."""
    import numpy as np

    rows = []
    for key in sorted({_condition(r) for r in good}):
        rs = [r for r in good if _condition(r) == key]
        rej = [r for r in rs if r["verdict"] in ("rejected", "error")]
        amb = sum("flip_margin" in (r.get("tripped") or []) for r in rej)
        acc = [r for r in rs if r not in rej]
        ok_e = np.array([e for r in acc for e, ok in zip(r["errors_mm"], r["point_ok"]) if ok and e is not None])
        rows.append([*key, len(rs), len(rej), _pct(len(rej) / len(rs)), amb,
                     sum(r["verdict"] == "partial" for r in rs),
                     *([f"{np.median(ok_e):.2f}", f"{ok_e.max():.2f}"] if len(ok_e) else ["-", "-"])])
    return rows


def _correct_fit(r: dict) -> bool:
    from batloc.campaign import TOL_MM

    e = [x for x in r.get("errors_mm") or [] if x is not None]
    return bool(e) and max(e) <= TOL_MM


def _refused_correct_fits(good: list[dict]) -> str:
    from batloc.gates import POINT_CHECKS

    rej = [r for r in good if r["verdict"] == "rejected"]
    right = [r for r in rej if _correct_fit(r)]
    module = [[g for g in (r.get("tripped") or []) if g not in POINT_CHECKS] for r in right]
    alone = Counter(m[0] for m in module if len(m) == 1)
    text = (f"{len(right)} of the {len(rej)} rejected good inputs were fitted correctly; the rest were really wrong "
            "(a point beyond the tolerance), so refusing them was right.\n\n")
    if alone:
        text += md_table(["the only module gate tripped (point checks apart)", "cases"],
                         [[k, v] for k, v in alone.most_common()])
    return text


def _rejected_cases(good: list[dict]) -> str:
    """Each rejected good input: the module gates it tripped (the point checks apart) and what its
    ``ok`` points would have been had the module gates let it through: the count and the worst
    error, so a refusal reads as a save (a point beyond the tolerance) or a loss."""
    from batloc.campaign import TOL_MM
    from batloc.gates import POINT_CHECKS

    rows, saves, alone = [], 0, Counter()
    for r in sorted((r for r in good if r["verdict"] == "rejected"), key=lambda r: r["index"]):
        module = [g for g in (r.get("tripped") or []) if g not in POINT_CHECKS]
        e = [x for x, s in zip(r.get("errors_mm") or [], r.get("point_status") or []) if s == "ok"]
        worst = max((x if x is not None else float("inf") for x in e), default=None)
        wrong = worst is not None and not worst <= TOL_MM
        saves += wrong
        if len(module) == 1:
            alone[(module[0], "save" if wrong else "loss")] += 1
        rows.append([r["index"], r["variant"], r.get("n_views", "-"), "yes" if r.get("fixture_given") else "no",
                     ", ".join(module) or "refused: " + (r.get("reasons") or ["?"])[0][:60], len(e),
                     "-" if worst is None else f"{worst:.2f}", "save" if wrong else "loss"])
    if not rows:
        return "None.\n"
    text = (f"Had the module gates let them through, {saves} of the {len(rows)} would have had an `ok` point beyond "
            f"{TOL_MM} mm (a save); the other {len(rows) - saves} were refused with every `ok` point within it "
            "(a loss). Module gates only: the point checks (" + ", ".join(POINT_CHECKS) + ") withhold points, "
            "they do not reject.\n\n")
    text += md_table(["case", "variant", "views", "fixture given", "module gates tripped", "ok points",
                      "worst ok error mm", "refusal"], rows)
    if alone:
        text += "\nRefused by one module gate alone:\n\n" + md_table(
            ["gate", "refusal", "cases"], [[g, k, v] for (g, k), v in sorted(alone.items())])
    return text


def _gate_values(good: list[dict]) -> list[list]:
    import numpy as np

    from batloc.gates import GateConfig

    limits = GateConfig().model_dump()
    vals: dict[str, list] = {}
    for r in good:
        if not _correct_fit(r):
            continue
        contact = (r.get("quality") or {}).get("contact_regions", 0) > 0
        for k, v in (r.get("gate_values") or {}).items():
            if v is None:
                continue
            if k == "max_stack_irregularity_mm":
                k = k + (" (with contact)" if contact else " (no contact)")
            vals.setdefault(k, []).append(float(v))
    rows = []
    for k in sorted(vals):
        v = np.array(vals[k])
        lim = limits.get(k.split(" ")[0], "")
        if k.endswith("(no contact)"):
            lim = limits.get("max_stack_irregularity_free_mm", "")
        rows.append([k, len(v), f"{np.median(v):.3g}", f"{v.max():.3g}", lim])
    return rows


DEFAULT_OUT = str(Path(__file__).parent / "results" / "fault_campaign.md")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=200)
    ap.add_argument("--preset", default="B")
    ap.add_argument("--bad-fraction", type=float, default=0.2)
    ap.add_argument("--cylindrical-fraction", type=float, default=0.15,
                    help="share of cylindrical-cell modules (0 for the campaigns recorded before that family)")
    ap.add_argument("--design-fraction", type=float, default=0.3,
                    help="share of module designs drawn per case (0 for the campaigns recorded before them)")
    ap.add_argument("--seed", type=int, default=2030, help="the campaign's seed")
    ap.add_argument("--workers", type=int, default=None, help="local Dask workers (default: the cores)")
    ap.add_argument("--scheduler", default=None, help="a running Dask scheduler, tcp://HOST:PORT")
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--find-up", action="store_true", help="the cases' up direction not given (placement found)")
    ap.add_argument("--report-only", action="store_true",
                    help="write the report from the records in OUT.jsonl as they are (a campaign stopped early)")
    a = ap.parse_args(argv)
    from batloc.campaign import read_records, run_campaign, summary_line

    header = machine_header()
    out = Path(a.out)
    records_path = out.with_suffix(".jsonl")

    def progress(rec, counts, done, total):
        if rec is not None:
            print(f"{done:5d}/{total} case {rec['index']:4d} {rec['variant']:40s} {rec['bad_input']:17s} -> "
                  f"{rec['verdict']:21s} {'; '.join(rec.get('reasons') or [])[:90]}", flush=True)

    if a.report_only:
        from collections import Counter as _C
        from types import SimpleNamespace

        records = sorted(read_records(records_path), key=lambda r: r["index"])
        s = SimpleNamespace(n_run=0, n_resumed=len(records), wall_s=0.0, tally=dict(_C(r["verdict"] for r in records)))
        a.cases = len(records)
    else:
        s = run_campaign(a.cases, a.seed, records_path, workers=a.workers, scheduler=a.scheduler, preset=a.preset,
                         bad_fraction=a.bad_fraction, cache_dir=out.parent / ".cache", on_result=progress,
                         up_given=not a.find_up, cylindrical_fraction=a.cylindrical_fraction,
                         design_fraction=a.design_fraction)
        records = sorted((r for r in read_records(records_path) if r["index"] < a.cases), key=lambda r: r["index"])
    out.write_text(report(records, a, s, header))
    print(f"{out}: {summary_line(s.tally)}")


if __name__ == "__main__":
    main()
