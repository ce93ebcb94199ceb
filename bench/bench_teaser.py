"""TEASER++ (ours) against the original C++ and against Open3D RANSAC and KISS-Matcher.

Part A, speed and agreement with the original: the 60 inputs in
``teaser_reference/synthetic`` (bunny units, noise bound 0.01), ours (exact and heuristic
max clique) timed as the median of ``--repeats`` calls after a warm-up, beside the original C++
TEASER++ times recorded in ``teaser_reference/results`` (median of 3 fresh solvers, same machine
kind); ratio = ours / C++ (below 1: ours is faster).

The original is also measured live, in the same run, when ``BATLOC_PEER_TEASER`` names its timing
driver (``teaser_peer_driver``, a small C++ program linking the original's static libraries; it
reads one input as text, "N noise_bound" then N lines "sx sy sz dx dy dz", and prints the median
solve() time of R fresh solvers after one warm-up solve, and R, t, as JSON). Without it Part A
says "peer not built" and gives the recorded times only. For every input, interleaved: the
original exact with 1 thread (OMP_NUM_THREADS=1), ours exact, the original exact on all cores,
the original heuristic (PMC_HEU) with 1 thread, ours heuristic; ``--repeats`` timed solves each.
The original's parameters are those of the recorded results: cbar2 1, no scale, GNC-TLS (1.4,
100 iterations, 1e-6), CHAIN TIM graph, kcore threshold 0.5, clique time limit 3600 s.

Building the peer (outside this repository, never committed; no network needed past ``fetch``;
``sh bench/peers/build_teaser_peer.sh`` does all of it, the driver's source is ours, in bench/peers):
MIT-SPARK/TEASER-plusplus f91cfdb (the shared data's commit), jingnanshi/pmc a2dfd61,
jingnanshi/spectra 5c4fb1d (the commit its CMake pins), ddiakopoulos/tinyply 69a729f, Eigen 3.4
(Debian's libeigen3-dev .deb, ``dpkg -x``), in /tmp/peers/teaser/{src,deps/...}; the one-line
fix of the shared data's "patched" runs (``params_ = params;`` at the top of
``RobustRegistrationSolver::reset(const Params&)``, else PMC_HEU is ignored; PMC_EXACT runs
are unchanged by it), then::

    cmake -S src -B build -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTS=OFF -DBUILD_DOC=OFF \
      -DBUILD_SHARED_LIBS=OFF -DENABLE_DIAGNOSTIC_PRINT=OFF \
      -DEigen3_DIR=$PWD/deps/eigen/usr/share/eigen3/cmake -DFETCHCONTENT_FULLY_DISCONNECTED=ON \
      -DFETCHCONTENT_SOURCE_DIR_PMC=$PWD/deps/pmc -DFETCHCONTENT_SOURCE_DIR_SPECTRA=$PWD/deps/spectra \
      -DFETCHCONTENT_SOURCE_DIR_TINYPLY=$PWD/deps/tinyply
    make -C build -j2 teaser_registration
    g++ -std=c++14 -O3 -DNDEBUG -fopenmp -Isrc/teaser/include -Ideps/pmc/include \
      -Ideps/eigen/usr/include/eigen3 driver/teaser_peer_driver.cc -o driver/teaser_peer_driver \
      build/teaser/libteaser_registration.a build/_deps/pmc-build/libpmc.a
    BATLOC_PEER_TEASER=/tmp/peers/teaser/driver/teaser_peer_driver \
      .venv/bin/python bench/bench_teaser.py --part-a-only

``--only N100_out90_k0 N1000_out95_k0`` runs Part A on those inputs alone and writes nothing.

Part B, robustness sweep in mm: the bunny scaled to 200 mm and a twin module's CAD surface
(~300 mm), N = 100..5000 correspondences, 50/90/95/99 % outliers (uniform in a ball of the
object's size around t), inlier noise uniform in a 0.1 mm ball (noise bound 0.1 mm), rotation
uniform on SO(3). Success: rotation error < 1 deg and translation error < 1 mm. Every method gets
the same correspondences in the same run: ours (exact), ours (heuristic), Open3D
``registration_ransac_based_on_correspondence``, KISS-Matcher's ``solve`` (its robust
solver on given correspondences).

Writes bench/results/teaser_sweep.md.  Run: ``.venv/bin/python bench/bench_teaser.py [--trials T] [--quick] [--part-a-only] [--only NAME ...]``
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from batloc.io import write_text_atomic  # noqa: E402
from batloc.registration.teaser import TeaserConfig, teaser_register  # noqa: E402
from batloc.transforms import rotation_error_deg  # noqa: E402

from _env import machine_header, md_table  # noqa: E402
from _teaser_synth import ball, mesh_surface_points, random_rotation  # noqa: E402

OUT = HERE / "results" / "teaser_sweep.md"
NS = (100, 500, 1000, 2000, 5000)
RATES = (50, 90, 95, 99)
PEER_ENV = "BATLOC_PEER_TEASER"
PEER_MISSING = f"peer not built (set {PEER_ENV} to the teaser_peer_driver binary, see bench/bench_teaser.py's docstring)"


def shared_data() -> Path:
    env = os.environ.get("BATLOC_SHARED_DATA")
    return Path(env) if env else HERE.parent.parent / "shared" / "data"


def _median_time(fn, n=5):
    ts = []
    out = None
    for _ in range(n):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


# --------------------------------------------------------------------------- part A
def peer_driver() -> str | None:
    """The original's timing driver named by ``BATLOC_PEER_TEASER``, or None (peer not built)."""
    p = os.environ.get(PEER_ENV)
    return p if p and os.path.isfile(p) and os.access(p, os.X_OK) else None


def _write_peer_input(path: Path, src, dst, nb: float) -> None:
    with open(path, "w") as fh:
        fh.write(f"{len(src)} {nb:.17g}\n")
        np.savetxt(fh, np.hstack([src, dst]), fmt="%.17g")


def _run_peer(driver: str, inp: Path, mode: str, reps: int, threads: int) -> dict:
    """One process of the original: one warm-up solve, then ``reps`` timed fresh solvers."""
    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    p = subprocess.run([driver, str(inp), "--mode", mode, "--reps", str(reps), "--warmup", "1"],
                       capture_output=True, text=True, env=env, timeout=3600)
    if p.returncode != 0:
        raise RuntimeError(f"{driver} {inp.name} {mode}: rc {p.returncode}: {p.stderr.strip()[-500:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _ok(R, t, z, nb) -> bool:
    return rotation_error_deg(np.asarray(R), z["R_gt"]) < 1 and float(np.linalg.norm(np.asarray(t) - z["t_gt"])) < nb


def part_a(base: Path, repeats: int, only=None) -> str:
    res = base / "results"
    ref = {}
    for name in ("upstream_PMC_EXACT_1thread", "upstream_PMC_EXACT", "patched_PMC_HEU_1thread"):
        for line in open(res / f"{name}.jsonl"):
            row = json.loads(line)
            ref[(name, row["file"])] = row
    files = sorted({f for (_, f) in ref}, key=lambda f: (int(f.split("_N")[1].split("_")[0]),
                                                          int(f.split("_out")[1].split("_")[0]), f))
    if only:
        files = [f for f in files if any(w in f for w in only)]
    driver = peer_driver()
    ncpu = os.cpu_count() or 1
    if not driver:
        print(f"original C++ live: {PEER_MISSING}; Part A uses the recorded times", file=sys.stderr, flush=True)
    la0 = os.getloadavg()
    z0 = np.load(base / files[0])
    teaser_register(z0["src"], z0["dst"], TeaserConfig(noise_bound=0.01))  # warm-up (kernel load)
    per, live = {}, {}
    with tempfile.TemporaryDirectory() as td:
        for f in files:
            with np.load(base / f) as npz:  # read once: NpzFile decompresses on every access
                z = {k: npz[k] for k in npz.files}
            nb = float(z["noise_bound"])
            inp = Path(td) / "input.txt"
            if driver:
                _write_peer_input(inp, z["src"], z["dst"], nb)
            out, pl = {}, {}
            for mode in ("exact", "heuristic"):
                if driver:  # interleaved: the original, then ours, on the same input
                    pl[(mode, 1)] = _run_peer(driver, inp, mode, repeats, 1)
                cfg = TeaserConfig(noise_bound=nb, clique=mode)
                t, r = _median_time(lambda: teaser_register(z["src"], z["dst"], cfg), repeats)
                out[mode] = (t, _ok(r.rotation, r.translation, z, nb), r.max_clique_size, r.rotation)
                if driver and mode == "exact" and ncpu > 1:
                    pl[(mode, ncpu)] = _run_peer(driver, inp, mode, repeats, ncpu)
            per[f] = out
            if driver:
                pe = pl[("exact", 1)]
                live[f] = dict(pl, ok=_ok(pe["R"], pe["t"], z, nb))
                print(f"{f}: ours exact {out['exact'][0]:.4g} s, C++ live 1t {pe['time_s']:.4g} s; ours heur "
                      f"{out['heuristic'][0]:.4g} s, C++ live heur 1t {pl[('heuristic', 1)]['time_s']:.4g} s",
                      file=sys.stderr, flush=True)
    la1 = os.getloadavg()
    rows = []
    for n in NS:
        for rate in RATES:
            fs = [f for f in files if f"_N{n}_out{rate}_" in f]
            if not fs:
                continue
            k = len(fs)
            ours_e = statistics.median(per[f]["exact"][0] for f in fs)
            ours_h = statistics.median(per[f]["heuristic"][0] for f in fs)
            c1 = statistics.median(ref[("upstream_PMC_EXACT_1thread", f)]["time_s"] for f in fs)
            c2 = statistics.median(ref[("upstream_PMC_EXACT", f)]["time_s"] for f in fs)
            ch = statistics.median(ref[("patched_PMC_HEU_1thread", f)]["time_s"] for f in fs)
            ok_e = sum(per[f]["exact"][1] for f in fs)
            ok_h = sum(per[f]["heuristic"][1] for f in fs)
            ok_c = sum(ref[("upstream_PMC_EXACT_1thread", f)]["rot_err_deg"] < 1
                       and ref[("upstream_PMC_EXACT_1thread", f)]["trans_err"] < 0.01 for f in fs)
            same_clique = sum(per[f]["exact"][2] == ref[("upstream_PMC_EXACT_1thread", f)]["max_clique_size"] for f in fs)
            row = [n, rate, f"{ok_e}/{k}", f"{ok_h}/{k}", f"{ok_c}/{k}", f"{same_clique}/{k}", ours_e, c1, c2,
                   ours_e / c1, ours_e / c2, ours_h, ch, ours_h / ch]
            if driver:
                l1 = statistics.median(live[f][("exact", 1)]["time_s"] for f in fs)
                ln = statistics.median(live[f][("exact", ncpu)]["time_s"] for f in fs) if ncpu > 1 else l1
                lh = statistics.median(live[f][("heuristic", 1)]["time_s"] for f in fs)
                d_ours = max(rotation_error_deg(per[f]["exact"][3], np.asarray(live[f][("exact", 1)]["R"])) for f in fs)
                d_rec = max(rotation_error_deg(np.asarray(ref[("upstream_PMC_EXACT_1thread", f)]["R"]),
                                               np.asarray(live[f][("exact", 1)]["R"])) for f in fs)
                row += [l1, ln, lh, ours_e / l1, ours_e / ln, ours_h / lh, f"{sum(live[f]['ok'] for f in fs)}/{k}",
                        f"{sum(per[f]['exact'][2] == live[f][('exact', 1)]['max_clique_size'] for f in fs)}/{k}",
                        d_ours, d_rec]
            rows.append(row)
    hdr = ["N", "outl %", "ok exact", "ok heur", "ok C++", "same clique", "ours exact s",
           "C++ exact 1t s", "C++ exact 2t s", "ratio 1t", "ratio 2t", "ours heur s",
           "C++ PMC_HEU 1t s", "ratio heur"]
    ratios_e = [r[9] for r in rows]
    ratios_h = [r[13] for r in rows]
    worst = max(rows, key=lambda r: r[9])
    peer_line = f"C++ live: {PEER_MISSING}; only the recorded times are given.\n\n"
    live_summary = ""
    if driver:
        hdr += ["C++ live exact 1t s", f"C++ live exact {ncpu}t s", "C++ live PMC_HEU 1t s", "ratio live 1t",
                f"ratio live {ncpu}t", "ratio live heur", "ok C++ live", "same clique live",
                "rot ours vs live deg (max)", "rot live vs recorded deg (max)"]
        lr1, lrn, lrh = ([r[i] for r in rows] for i in (17, 18, 19))
        lw = max(rows, key=lambda r: r[17])
        n100 = [r for r in rows if r[0] == 100]
        live_summary = (f"**Ratio ours/C++ measured live in this run (exact vs PMC_EXACT, 1 thread): median "
                        f"{statistics.median(lr1):.2f}, max {max(lr1):.2f} (N={lw[0]}, {lw[1]} %); exact vs PMC_EXACT "
                        f"on {ncpu} threads: median {statistics.median(lrn):.2f}, max {max(lrn):.2f}; heuristic vs "
                        f"PMC_HEU 1 thread: median {statistics.median(lrh):.2f}, max {max(lrh):.2f}"
                        + (f"; N = 100: max {max(max(r[17], r[18], r[19]) for r in n100):.2f}" if n100 else "")
                        + ".** Below 1 = ours faster.\n\n")
        peer_line = (f"C++ live: `{driver}` (TEASER++ f91cfdb + the params fix, static libs, -O3, OpenMP, "
                     "diagnostic print off), one process per input, mode and thread count, one warm-up solve then "
                     f"{repeats} timed solve() calls, each with a fresh solver; interleaved with ours per input "
                     f"(C++ exact 1t, ours exact, C++ exact {ncpu}t, C++ PMC_HEU 1t, ours heur).\n\n")
    return ("## Part A: the original's 60 inputs (teaser_reference/synthetic), time and ratio to the C++\n\n"
            f"Ours: median of {repeats} calls per input, then the median over the 3 instances; C++: the recorded "
            "medians (results/*.jsonl). ok = rotation < 1 deg and translation < noise bound vs the truth. "
            "'same clique' = our exact max clique has the original's size.\n\n"
            + peer_line
            + f"Load average during Part A: {la0[0]:.2f} at start, {la1[0]:.2f} at end"
            + (f"; inputs: {len(files)} of 60 (--only {' '.join(only)})" if only else "") + ".\n\n"
            + live_summary
            + f"**Ratio ours/C++ (exact vs upstream PMC_EXACT, 1 thread): median {statistics.median(ratios_e):.2f}, "
            f"max {max(ratios_e):.2f} (N={worst[0]}, {worst[1]} %); heuristic vs PMC_HEU 1 thread: median "
            f"{statistics.median(ratios_h):.2f}, max {max(ratios_h):.2f}.** Below 1 = ours faster.\n\n"
            + md_table(hdr, rows))


# --------------------------------------------------------------------------- part B
def _bunny_mm(base: Path, n: int, rng) -> np.ndarray:
    from _teaser_synth import bunny_mesh, surface_points

    return 200.0 * surface_points(bunny_mesh(base.parent), n, rng)


def _module_surface():
    from batloc.sim import small_case

    V, F = small_case(0).reference_mesh
    return np.asarray(V, float), np.asarray(F, int)


def _surface(V, F, n, rng):
    p = mesh_surface_points(V, F, n, rng)
    return p - p.mean(0)


def _problem(src, rate, rng, nb):
    n = len(src)
    size = float(np.ptp(src, axis=0).max())
    R = random_rotation(rng)
    t = rng.uniform(-size, size, 3)
    n_in = n - int(round(rate / 100 * n))
    mask = np.zeros(n, bool)
    mask[rng.choice(n, n_in, replace=False)] = True
    dst = src @ R.T + t + ball(rng, n, nb)
    dst[~mask] = t + ball(rng, int((~mask).sum()), size)
    return dst, R, t


def _ransac(src, dst, nb, max_iter):
    import open3d as o3d

    reg = o3d.pipelines.registration
    a = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src))
    b = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dst))
    idx = np.arange(len(src), dtype=np.int32)
    corr = o3d.utility.Vector2iVector(np.stack([idx, idx], 1))
    d = 3 * nb
    r = reg.registration_ransac_based_on_correspondence(
        a, b, corr, d, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9)], reg.RANSACConvergenceCriteria(max_iter, 0.999))
    T = np.asarray(r.transformation)
    return T[:3, :3], T[:3, 3]


def _kiss(src, dst, nb):
    import kiss_matcher

    c = kiss_matcher.KISSMatcherConfig(1.0)
    c.solver_noise_bound = nb
    c.robin_noise_bound = nb
    m = kiss_matcher.KISSMatcher(c)
    sol = m.solve(np.ascontiguousarray(src.T), np.ascontiguousarray(dst.T))
    if not sol.valid:
        return np.eye(3), np.full(3, np.inf)
    return np.asarray(sol.rotation), np.asarray(sol.translation).ravel()


def part_b(base: Path, trials: int, ns, ransac_iter: int) -> str:
    nb = 0.1
    methods = {
        "ours exact": lambda s, d: (lambda r: (r.rotation, r.translation))(
            teaser_register(s, d, TeaserConfig(noise_bound=nb, clique="exact", clique_time_limit_s=10))),
        "ours heuristic": lambda s, d: (lambda r: (r.rotation, r.translation))(
            teaser_register(s, d, TeaserConfig(noise_bound=nb, clique="heuristic"))),
        "Open3D RANSAC": lambda s, d: _ransac(s, d, nb, ransac_iter),
    }
    kiss_note = ""
    try:
        import kiss_matcher  # noqa: F401

        methods["KISS-Matcher"] = lambda s, d: _kiss(s, d, nb)
    except ImportError as e:  # say why in the table
        kiss_note = f"KISS-Matcher not available: {e}\n\n"
    V, F = _module_surface()
    objects = {"bunny 200 mm": lambda n, rng: _bunny_mm(base, n, rng),
               "module (twin CAD)": lambda n, rng: _surface(V, F, n, rng)}
    teaser_register(np.random.default_rng(0).normal(size=(50, 3)), np.random.default_rng(1).normal(size=(50, 3)))
    rows = []
    for oname, gen in objects.items():
        for n in ns:
            for rate in RATES:
                stats = {m: [[], []] for m in methods}
                for k in range(trials):
                    rng = np.random.default_rng([n, rate, k, len(oname)])
                    src = gen(n, rng)
                    dst, R, t = _problem(src, rate, rng, nb)
                    for m, fn in methods.items():
                        t0 = time.perf_counter()
                        Re, te = fn(src, dst)
                        dt = time.perf_counter() - t0
                        ok = rotation_error_deg(Re, R) < 1.0 and float(np.linalg.norm(te - t)) < 1.0
                        stats[m][0].append(ok)
                        stats[m][1].append(dt)
                row = [oname, n, rate, n - int(round(rate / 100 * n))]
                for m in methods:
                    row += [f"{sum(stats[m][0])}/{trials}", statistics.median(stats[m][1])]
                rows.append(row)
                print(oname, n, rate, row[4:], flush=True)
    hdr = ["object", "N", "outl %", "inliers"]
    for m in methods:
        hdr += [f"{m} ok", f"{m} s"]
    return ("## Part B: robustness sweep in mm (same correspondences for every method, same run)\n\n"
            f"{trials} trials per cell; time = median per call. RANSAC: 3-point samples, edge-length checker 0.9, "
            f"inlier distance {3 * nb:.2g} mm, at most {ransac_iter} iterations, confidence 0.999. KISS-Matcher "
            f"{_kiss_version()}: KISSMatcherConfig(1.0) with solver/robin noise bounds = {nb} mm, ``solve`` on "
            "the given correspondences (its own FPFH front end is not used).\n\n" + kiss_note
            + md_table(hdr, rows))


def _kiss_version() -> str:
    try:
        from importlib.metadata import version

        return version("kiss-matcher")
    except Exception:  # noqa: BLE001 - only for the label
        return "(not installed)"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--ransac-iter", type=int, default=100000)
    ap.add_argument("--quick", action="store_true", help="N = 100, 1000 only in part B")
    ap.add_argument("--part-a-only", action="store_true", help="rewrite only part A (keeps part B of the file)")
    ap.add_argument("--only", nargs="+", default=None, metavar="NAME",
                    help="part A on the inputs whose file name contains one of these (e.g. N100_out90_k0); "
                    "prints the table, writes nothing")
    args = ap.parse_args()
    base = shared_data() / "teaser_reference"
    header = machine_header()
    a = part_a(base, args.repeats, args.only)
    print(a, flush=True)
    if args.only:
        return
    if args.part_a_only and OUT.exists():
        old = OUT.read_text()
        b = old[old.index("## Part B"):]
    else:
        b = part_b(base, args.trials, (100, 1000) if args.quick else NS, args.ransac_iter)
    text = ("# TEASER++ benchmark (bench/bench_teaser.py)\n\n" + header
            + f"- load average at end: {os.getloadavg()[0]:.2f}\n\n" + a + "\n" + b)
    write_text_atomic(OUT, text)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
