"""BCPD side by side: ours (in-process, warm) and the original C program (bcpd 0.98, its own
build, its default threads) on the reference cases, in the same run, interleaved.

The original is found through ``BATLOC_PEER_BCPD`` (path of its binary, built from
github:ohirose/bcpd with its own makefile); without it the table says "peer not built" and
only our times are given. For every case and repetition: the original runs once (a fresh
process, reading its text inputs, writing y), then ours once (``bcpd()`` in this process,
inputs already loaded); the table gives medians of ``--reps`` repetitions and the ratio
original / ours (> 1: ours faster), plus how far the outputs are apart.

    .venv/bin/python bench/bench_bcpd_side_by_side.py [--reps 3] [--only monkey bunny] [--skip armadillo]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batloc.registration.bcpd import BCPDConfig, bcpd  # noqa: E402

from _env import machine_header, md_table  # noqa: E402
from bench_bcpd import CASES, DATA  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: the cases of issue 17, by (case, words of the variant); the imq variant is not in CASES
IMQ = ("monkey2000", "dense imq (-G1 -b1)", "probreg_monkey2000/monkey2000-target.txt",
       "probreg_monkey2000/monkey2000-source.txt", "probreg_monkey2000/y_C_dense_imq.txt",
       dict(omega=0.1, beta=1.0, lmbd=200, gamma=10, tol=1e-6, kernel="imq", seed=1))
SELECT = [("fish2d", "dense"), ("monkey2000", "dense gauss"), ("monkey2000", "imq"),
          ("monkey", "-J300"), ("monkey", "-DB"), ("bunny", "demoB"), ("face", "-DB"),
          ("armadillo", "-f0.3"), ("armadillo", "demoA")]
_FLAGS = dict(omega="-w", beta="-b", lmbd="-l", gamma="-g", tol="-c", seed="-r", nystrom_p="-J",
              nystrom_g="-K", kdtree_sigma="-f", downsample="-D")


def peer_args(kw: dict) -> list[str]:
    """The original's command-line flags for one of our configs (same algorithm)."""
    args = [f"{_FLAGS[k]}{v}" for k, v in kw.items() if k in _FLAGS]
    if kw.get("kdtree"):
        args.append("-p")
    if kw.get("kernel", "gauss") == "imq":
        args.append("-G1")
    return args + ["-n500"]


def cases():
    out = []
    for name, words in SELECT:
        pool = CASES + [IMQ + (None,) * 7]
        c = next(c for c in pool if c[0] == name and words in c[1])
        out.append(c[:6])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--only", nargs="+", default=None, help="only cases whose name+variant contain these")
    ap.add_argument("--skip", nargs="+", default=[], help="skip cases whose name+variant contain these")
    ap.add_argument("--peer-threads", type=int, default=None,
                    help="run the original with OMP_NUM_THREADS / OPENBLAS_NUM_THREADS = this (default: its own)")
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "bcpd_side_by_side.md"))
    a = ap.parse_args(argv)
    header = machine_header()
    peer = os.environ.get("BATLOC_PEER_BCPD")
    have_peer = bool(peer) and Path(peer).is_file()
    if not have_peer:
        print("original: peer not built (set BATLOC_PEER_BCPD to the binary)", file=sys.stderr)
    todo = [c for c in cases() if (not a.only or any(w in f"{c[0]} {c[1]}" for w in a.only))
            and not any(w in f"{c[0]} {c[1]}" for w in a.skip)]
    # warm-up: numba kernels loaded, thread pool started
    fx = DATA / "fish2d"
    bcpd(np.loadtxt(fx / "fish-x.txt"), np.loadtxt(fx / "fish-y.txt"), BCPDConfig(gamma=3.0))
    env = dict(os.environ)
    if a.peer_threads:
        env.update(OMP_NUM_THREADS=str(a.peer_threads), OPENBLAS_NUM_THREADS=str(a.peer_threads))
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for name, variant, xf, yf, reff, kw in todo:
            print(f"{name} {variant} ...", file=sys.stderr, flush=True)
            X, Y, Yref = (np.loadtxt(DATA / f) for f in (xf, yf, reff))
            cfg = BCPDConfig(max_iter=500, **kw)
            ours, orig, res, yp = [], [], None, None
            cmd = [peer, "-x", str(DATA / xf), "-y", str(DATA / yf), *peer_args(kw), "-q", "-W", "-sy",
                   f"-o{td}/p_"] if have_peer else None
            for _ in range(a.reps):
                if cmd:
                    t0 = time.perf_counter()
                    subprocess.run(cmd, capture_output=True, check=True, cwd=td, env=env)
                    orig.append(time.perf_counter() - t0)
                    yp = np.loadtxt(f"{td}/p_y.txt")
                t0 = time.perf_counter()
                res = bcpd(X, Y, cfg)
                ours.append(time.perf_counter() - t0)
                print(f"    ours {ours[-1]:.3f} s, original {orig[-1] if orig else float('nan'):.3f} s",
                      file=sys.stderr, flush=True)
            diag = float(np.linalg.norm(np.ptp(X, axis=0)))
            to = float(np.median(ours))
            tp = float(np.median(orig)) if orig else "peer not built"
            d_peer = float(np.linalg.norm(res.y - yp, axis=1).mean()) / diag if yp is not None else "-"
            rows.append([name, variant, len(X), len(Y), to, tp, tp / to if orig else "-", res.n_iter,
                         d_peer, float(np.linalg.norm(res.y - Yref, axis=1).mean()) / diag,
                         " ".join(peer_args(kw)), a.reps])
            print("   ", rows[-1], file=sys.stderr, flush=True)
            write(a, header, have_peer, peer, rows, env)  # after every case: a cut-off run keeps its rows


def write(a, header, have_peer, peer, rows, env):
    la = os.getloadavg()
    cols = ["case", "variant", "N", "M", "ours s (median)", "original s (median)", "original / ours",
            "our loops", "mean |ours - original| / diag", "mean |ours - reference file| / diag",
            "original's flags", "reps"]
    text = ("# BCPD side by side: ours vs the original C program (bcpd 0.98), one run, interleaved\n\n"
            + header + f"- load average at end: {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f}\n"
            f"- original: `{peer if have_peer else 'peer not built'}` (its own makefile: -O3 -fopenmp, "
            f"OpenBLAS; default threads, OMP_NUM_THREADS={env.get('OMP_NUM_THREADS', 'unset')}), "
            "a fresh process per run, its time includes reading its text inputs; ours: `bcpd()` in this "
            "process after a warm-up, E-step threads = all cores (`BCPDConfig.threads`), BLAS 1 thread.\n"
            "- each repetition runs the original then ours; medians of the repetitions shown. With -J/-K/-D "
            "both draw random samples with different generators, so their outputs differ by about the "
            "spread of the method; dense runs are deterministic.\n"
            f"- command: `bench/bench_bcpd_side_by_side.py --reps {a.reps}"
            f"{' --only ' + ' '.join(a.only) if a.only else ''}{' --skip ' + ' '.join(a.skip) if a.skip else ''}"
            f"{f' --peer-threads {a.peer_threads}' if a.peer_threads else ''}`\n\n"
            + md_table(cols, rows))
    Path(a.out).write_text(text)
    return text


if __name__ == "__main__":
    main()
