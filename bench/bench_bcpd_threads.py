"""BCPD on one thread vs all cores (``BCPDConfig.threads``), same process, interleaved.

For each case: ``threads=1`` then ``threads=None`` (all cores), ``--reps`` times; medians of the
total and of the E-step / M-step shares, the speed-up, and whether the outputs are identical
(they must be: the work is cut into fixed ranges whatever the thread count).

    .venv/bin/python bench/bench_bcpd_threads.py [--reps 3] [--only monkey2000 bunny]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batloc.registration.bcpd import BCPDConfig, bcpd  # noqa: E402

from _env import machine_header, md_table  # noqa: E402
from bench_bcpd_side_by_side import DATA, REPO, cases  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--only", nargs="+", default=["monkey2000 dense gauss", "monkey demoA", "bunny"])
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "bcpd_threads.md"))
    a = ap.parse_args(argv)
    header = machine_header()
    fx = DATA / "fish2d"
    bcpd(np.loadtxt(fx / "fish-x.txt"), np.loadtxt(fx / "fish-y.txt"), BCPDConfig(gamma=3.0))  # warm-up
    rows = []
    for name, variant, xf, yf, _, kw in cases():
        if not any(w in f"{name} {variant}" for w in a.only):
            continue
        X, Y = np.loadtxt(DATA / xf), np.loadtxt(DATA / yf)
        t = {1: [], None: []}
        out = {}
        for _ in range(a.reps):
            for th in (1, None):
                t0 = time.perf_counter()
                res = bcpd(X, Y, BCPDConfig(max_iter=500, threads=th, **kw))
                t[th].append((time.perf_counter() - t0, res.timings["estep"], res.timings["mstep"]))
                out[th] = res.y
        m1, mn = np.median(np.array(t[1]), axis=0), np.median(np.array(t[None]), axis=0)
        rows.append([name, variant, *m1, *mn, m1[0] / mn[0], m1[1] / mn[1], m1[2] / mn[2],
                     bool(np.array_equal(out[1], out[None])), a.reps])
        print(rows[-1], file=sys.stderr, flush=True)
    la = os.getloadavg()
    cols = ["case", "variant", "1 thread total s", "E-step s", "M-step s", f"{os.cpu_count()} threads total s",
            "E-step s", "M-step s", "speed-up total", "E-step", "M-step", "identical output", "reps"]
    text = ("# BCPD: one thread vs all cores, same process, interleaved\n\n" + header
            + f"- load average at end: {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f}\n"
            f"- command: `bench/bench_bcpd_threads.py --reps {a.reps} --only {' '.join(a.only)}`\n\n"
            + md_table(cols, rows))
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
