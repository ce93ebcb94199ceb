"""BCPD / BCPD++ against the reference C program on its own cases (../shared/data/bcpd_reference).

For every case and variant: the same settings as the reference's command line, our wall and
CPU time (median of ``--reps`` runs, all runs in this one process), the reference's wall/CPU
time from the case README (same machine kind, 2 cores), the ratio, and the accuracy of both
(GT error = mean |y_i - x_i| over corresponding rows, NN distance to the target) plus the mean
distance between our output and the reference's output.

    .venv/bin/python bench/bench_bcpd.py [--quick] [--reps 3] [--dense-monkey]

Writes bench/results/bcpd_reference.md.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batloc.registration.bcpd import BCPDConfig, bcpd  # noqa: E402

from _env import machine_header, md_table  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("BATLOC_SHARED_DATA", REPO.parent / "shared" / "data")) / "bcpd_reference"

#: (case, variant, target file, source file, reference output, our config, GT rows,
#:  reference wall s, reference CPU s, reference loops, reference GT err) -- the reference's
#:  numbers are quoted from each case's README.txt (medians of 3 runs, 2 cores).
ACC = dict(nystrom_p=300, nystrom_g=70, kdtree=True)
CASES = [
    ("fish2d", "demoA dense", "fish2d/fish-x.txt", "fish2d/fish-y.txt", "fish2d/y_demoA.txt",
     dict(omega=0.0, beta=2.0, lmbd=2.0, gamma=3.0, tol=1e-6), None, 0.01, None, 55, 0.00202, False),
    ("monkey2000", "dense gauss", "probreg_monkey2000/monkey2000-target.txt",
     "probreg_monkey2000/monkey2000-source.txt", "probreg_monkey2000/y_C_dense_gauss.txt",
     dict(omega=0.1, beta=2.0, lmbd=200, gamma=10, tol=1e-6, seed=1), None, 22.7, 22.5, 95, 0.00085, False),
    ("monkey2000", "dense imq (-G1 -b1)", "probreg_monkey2000/monkey2000-target.txt",
     "probreg_monkey2000/monkey2000-source.txt", "probreg_monkey2000/y_C_dense_imq.txt",
     dict(omega=0.1, beta=1.0, lmbd=200, gamma=10, tol=1e-6, kernel="imq", seed=1), None, 20.3, 20.2, 83,
     0.000092, False),
    ("monkey", "demoA -J300 -K70 -p", "monkey/monkey-y.txt", "monkey/monkey-x.txt", "monkey/y_demoA.txt",
     dict(omega=0.1, beta=2.0, lmbd=200, gamma=10, tol=1e-6, seed=1, **ACC), None, 8.35, 16.4, 108, 0.000909,
     False),
    ("monkey", "pp -DB,2000,0.08", "monkey/monkey-y.txt", "monkey/monkey-x.txt", "monkey/y_pp_D2000.txt",
     dict(omega=0.1, beta=2.0, lmbd=200, gamma=10, tol=1e-6, seed=1, downsample="B,2000,0.08", **ACC), None,
     3.06, 6.0, 147, 0.0171, False),
    ("bunny", "demoB -J300 -K70 -p", "bunny/bunny-x-co.txt", "bunny/bunny-y.txt", "bunny/y_demoB.txt",
     dict(omega=0.1, beta=2.0, lmbd=100, gamma=10, tol=1e-6, seed=1, **ACC), 8171, 12.9, 25.4, 226, 0.00764,
     False),
    ("bunny", "pp -DB,2000,0.08", "bunny/bunny-x-co.txt", "bunny/bunny-y.txt", "bunny/y_pp_D2000.txt",
     dict(omega=0.1, beta=2.0, lmbd=100, gamma=10, tol=1e-6, seed=1, downsample="B,2000,0.08", **ACC), 8171,
     2.2, 4.4, 110, 0.0496, False),
    ("face", "demoA -J300 -K150 -p", "face/face-y.txt", "face/face-x.txt", "face/y_demoA.txt",
     dict(omega=0.0, beta=0.3, lmbd=1e4, gamma=10, tol=1e-6, seed=2, nystrom_p=300, nystrom_g=150,
          kdtree=True), None, 48.0, 93.3, 156, 2.16, True),
    ("face", "pp -DB,5000,0.05", "face/face-y.txt", "face/face-x.txt", "face/y_pp_D5000.txt",
     dict(omega=0.0, beta=0.3, lmbd=1e4, gamma=10, tol=1e-6, seed=2, nystrom_p=300, nystrom_g=150,
          kdtree=True, downsample="B,5000,0.05"), None, 11.6, 22.7, 148, 3.07, True),
    ("armadillo", "demoA -J300 -K70 -p", "armadillo/armadillo-x.txt", "armadillo/armadillo-y.txt",
     "armadillo/y_demoA.txt", dict(omega=0.0, beta=2.0, lmbd=20, gamma=10, tol=1e-6, seed=1, **ACC), None,
     85.5, 161, 73, 0.00822, True),
    ("armadillo", "pp -f0.3 -DB,5000,0.02", "armadillo/armadillo-x.txt", "armadillo/armadillo-y.txt",
     "armadillo/y_demoPlusPlus.txt", dict(omega=0.0, beta=2.0, lmbd=50, gamma=10, tol=1e-6, seed=1,
                                          kdtree_sigma=0.3, downsample="B,5000,0.02", **ACC), None,
     9.4, 18.5, 332, 0.0118, True),
]
DENSE_MONKEY = ("monkey", "dense (no acceleration)", "monkey/monkey-y.txt", "monkey/monkey-x.txt",
                "monkey/y_dense.txt", dict(omega=0.1, beta=2.0, lmbd=200, gamma=10, tol=1e-6, seed=1,
                                           dense_max_points=10**6, dense_max_pairs=10**12),
                None, 365.0, 631.0, 91, 0.000799, True)


def _gt(y, X, rows):
    n = len(y) if rows is None else rows
    return float(np.linalg.norm(y[:n] - X[:n], axis=1).mean())


def run_case(case, reps: int):
    name, variant, xf, yf, reff, kw, rows, ref_wall, ref_cpu, ref_loops, ref_gt, big = case
    X, Y, Yref = (np.loadtxt(DATA / f) for f in (xf, yf, reff))
    cfg = BCPDConfig(max_iter=500, **kw)
    walls, cpus = [], []
    for _ in range(1 if big else reps):
        c0, w0 = time.process_time(), time.perf_counter()
        res = bcpd(X, Y, cfg)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    wall, cpu = float(np.median(walls)), float(np.median(cpus))
    nn = float(cKDTree(X).query(res.y)[0].mean())
    nn_ref = float(cKDTree(X).query(Yref)[0].mean())
    diag = float(np.linalg.norm(np.ptp(X, axis=0)))
    diff = float(np.linalg.norm(res.y - Yref, axis=1).mean())
    return [name, variant, len(X), len(Y), wall, cpu, ref_wall, ref_cpu if ref_cpu else "-",
            ref_wall / wall, res.n_iter, ref_loops, _gt(res.y, X, rows), ref_gt, nn, nn_ref, diff, diff / diag,
            len(walls)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="skip the large cases (face, armadillo)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--dense-monkey", action="store_true", help="also the dense monkey (minutes)")
    ap.add_argument("--only", nargs="+", default=None, help="run only the variants containing these words")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "bcpd_reference.md"))
    a = ap.parse_args(argv)
    header = machine_header()
    cases = [c for c in CASES if not (a.quick and c[-1])]
    if a.dense_monkey:
        cases.append(DENSE_MONKEY)
    if a.only:
        cases = [c for c in cases if any(w in f"{c[0]} {c[1]}" for w in a.only)]
    rows = []
    for c in cases:
        print(f"{c[0]} {c[1]} ...", file=sys.stderr, flush=True)
        rows.append(run_case(c, a.reps))
        print("   ", rows[-1], file=sys.stderr, flush=True)
    cols = ["case", "variant", "N", "M", "ours wall s", "ours CPU s", "ref wall s", "ref CPU s",
            "speed-up (wall)", "loops", "ref loops", "GT err", "ref GT err", "NN dist", "ref NN dist",
            "mean |ours - ref|", "/ diagonal", "runs"]
    la = os.getloadavg()
    text = ("# BCPD / BCPD++ vs the reference C program (bcpd 0.98) on its own cases\n\n" + header +
            f"- load average at end: {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f}\n"
            "- reference times: from each case's README (medians of 3 runs, same machine kind, 2 cores, "
            "2 OpenMP threads); ours: median of the runs shown, wall and process CPU time, BLAS capped at 1 "
            "thread (`BCPDConfig.blas_threads`), in one process.\n"
            "- GT err: mean |y_i - x_i| over corresponding rows (bunny: the first 8171 target rows; face: the "
            "row-wise distance, only a rough check, see its README). NN dist: mean distance of the deformed "
            "source to the nearest target point. With -J/-K/-D the result depends on the random draws, so "
            "ours and the reference's differ by about the spread of the method; dense runs are deterministic.\n"
            f"- command: `.venv/bin/python bench/bench_bcpd.py{' --quick' if a.quick else ''} --reps {a.reps}"
            f"{' --dense-monkey' if a.dense_monkey else ''}{' --only ' + ' '.join(a.only) if a.only else ''}"
            f"{' --out ' + a.out if a.out != ap.get_default('out') else ''}`\n\n" + md_table(cols, rows))
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
