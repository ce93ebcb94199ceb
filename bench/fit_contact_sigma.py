"""Fit the contact term of the support points' sigma on campaign records with truth.

The contact term (``contact.sigma_mm`` at a contact region, falling linearly to 0 at
``contact.sigma_radius_mm``; :func:`batloc.contact.contact_term`) is what a point near a clamp
that was not given (``--fixture``) carries for the fit being less sure there. This script refits
both by maximum likelihood (3D errors Maxwell distributed, :func:`batloc.uncertainty.maxwell_neg_log_lik`)
on the support points of campaign records that have contact regions, and reports, per band of
distance to the contact, the share of errors within 2.8 sigma and the points that would be
``ok`` beyond 2 mm, before and after.

Usage::

    python bench/fit_contact_sigma.py RECORDS.jsonl [...] --out bench/results/contact_sigma.md

Records: ``batloc campaign`` output (``contact_distance_mm`` per point, from the seventh session
on). Rejected results, wrong inputs and points more than 20 mm off (a wrong pose, not a contact)
are left out. The other terms of each point's sigma are taken as reported, less the contact
term of the configuration the records were made with (``--was SIGMA_MM,RADIUS_MM``).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from batloc.campaign import TOL_MM  # noqa: E402
from batloc.contact import ContactConfig, contact_term  # noqa: E402
from batloc.gates import GateConfig  # noqa: E402
from batloc.uncertainty import COVERAGE_K, maxwell_neg_log_lik  # noqa: E402

BANDS = ((0.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, np.inf))


def load(paths):
    rows = []
    for p in paths:
        for line in open(p):
            r = json.loads(line)
            if r.get("bad_input", "none") != "none" or r.get("status") in ("rejected", "error", "input_error"):
                continue
            cd = r.get("contact_distance_mm") or []
            if not cd or all(d is None for d in cd):
                continue
            for e, s, d, st in zip(r["errors_mm"], r["sigma_mm"], cd, r["point_status"]):
                if e is None or s is None or e > 20.0:
                    continue
                rows.append((f"{r['seed']}/{r['index']}", e, s, np.inf if d is None else d, st))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("records", nargs="+")
    ap.add_argument("--out", default=None)
    ap.add_argument("--was", default=None, help="SIGMA_MM,RADIUS_MM of the records (default: today's defaults)")
    a = ap.parse_args(argv)
    rows = load(a.records)
    if len(rows) < 30:
        print(f"only {len(rows)} support points near contact in {a.records}: need >= 30", file=sys.stderr)
        return 2
    case = np.array([r[0] for r in rows])
    e = np.array([r[1] for r in rows])
    s = np.array([r[2] for r in rows])
    d = np.array([r[3] for r in rows])
    unseen = np.array([r[4] == "unseen" for r in rows])
    was = ContactConfig()
    if a.was:
        sm, rad = (float(x) for x in a.was.split(","))
        was = was.model_copy(update={"sigma_mm": sm, "sigma_radius_mm": rad})
    base2 = np.maximum(s ** 2 - contact_term(d, was) ** 2, 1e-6)
    max_sigma = GateConfig().max_sigma_mm

    def var(sm, rad):
        c = was.model_copy(update={"sigma_mm": sm, "sigma_radius_mm": rad})
        return base2 + contact_term(d, c) ** 2

    grid_s, grid_r = np.arange(0.0, 4.01, 0.05), np.arange(5.0, 80.01, 2.5)
    nll = np.array([[maxwell_neg_log_lik(var(sm, rad), e) for rad in grid_r] for sm in grid_s])
    i, j = np.unravel_index(np.argmin(nll), nll.shape)
    best = (float(grid_s[i]), float(grid_r[j]))

    def table(sm, rad):
        sig = np.sqrt(var(sm, rad))
        ok = (sig <= max_sigma) & ~unseen
        out = []
        for lo, hi in BANDS:
            m = (d >= lo) & (d < hi)
            if not m.any():
                continue
            out.append((f"{lo:g}-{hi:g}", int(m.sum()), float(np.mean(e[m] <= COVERAGE_K * sig[m])),
                        int((ok & m).sum()), int((ok & m & (e > TOL_MM)).sum()),
                        float(np.max(e[m & ok])) if (ok & m).any() else float("nan")))
        return out

    lines = [
        "# Contact term of sigma, refitted on campaign records with truth",
        "",
        f"`python bench/fit_contact_sigma.py {' '.join(a.records)}`",
        "",
        f"{len(e)} support points of {len(set(case))} accepted good cases with contact regions "
        f"(fixture in contact, not given); points more than 20 mm off left out.",
        "",
        f"Maximum likelihood (Maxwell): `contact.sigma_mm` = {best[0]:.2f}, "
        f"`contact.sigma_radius_mm` = {best[1]:.1f} (the records were made with "
        f"{was.sigma_mm:g}, {was.sigma_radius_mm:g}).",
        "",
    ]
    for name, (sm, rad) in (("records' term", (was.sigma_mm, was.sigma_radius_mm)), ("refitted", best)):
        lines += [f"## {name}: sigma_mm {sm:g}, radius {rad:g} mm", "",
                  "| distance to contact (mm) | points | within 2.8 sigma | would be ok | ok beyond 2 mm | max ok error (mm) |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {b} | {n} | {c:.3f} | {nok} | {bad} | {mx:.2f} |" for b, n, c, nok, bad, mx in table(sm, rad)]
        lines.append("")
    text = "\n".join(lines)
    print(text)
    if a.out:
        Path(a.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
