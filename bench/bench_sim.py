"""Digital-twin benchmark: generation time, point counts, sensor statistics, file sizes and
checkerboard detection over a few seeds. Writes bench/results/sim.md.

    .venv/bin/python bench/bench_sim.py [--seeds 0 1 2 3 4 5]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _env import machine_header, md_table  # noqa: E402


def _detect_rate(scene) -> tuple[int, int]:
    import cv2

    ok = 0
    for _, rgb in scene.captures:
        found, _ = cv2.findChessboardCorners(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), scene.board.inner_corners,
                                             flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
        ok += bool(found)
    return ok, len(scene.captures)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "sim.md"))
    args = ap.parse_args()
    from batloc.sim import simulate_case, small_case, write_case

    header = machine_header()
    rows, srows = [], []
    for seed in args.seeds:
        la = os.getloadavg()[0]
        t0 = time.perf_counter()
        case = simulate_case(seed)
        t_sim = time.perf_counter() - t0
        with tempfile.TemporaryDirectory() as d:
            t1 = time.perf_counter()
            write_case(case, d)
            t_write = time.perf_counter() - t1
            files = list(Path(d).rglob("*"))
            size = sum(f.stat().st_size for f in files if f.is_file()) / 1e6
            npz = [f.stat().st_size / 1e6 for f in files if f.suffix == ".npz"]
        c = case.params["counts"]
        err = np.concatenate([np.linalg.norm(v.points - cl, axis=1)[m & ~f] for (_, v), cl, m, f in
                              zip(case.views, case.view_clean, case.view_is_module, case.view_flying)])
        fly = np.concatenate(case.view_flying).mean()
        tt, he = _detect_rate(case.turntable_captures), _detect_rate(case.handeye_captures)
        tm = case.timings_s
        rows.append([seed, case.module.kind, case.module.n_cells, f"{case.deformation.stack_length_change_mm:+.2f}",
                     int(np.median(c["view_points"])), int(np.median(c["view_module_points"])), c["scan_points"],
                     f"{c['visible_support_points']}/{c['support_points']}", f"{np.median(err):.3f}",
                     f"{100 * fly:.2f}", f"{tt[0]}/{tt[1]}", f"{he[0]}/{he[1]}"])
        srows.append([seed, f"{tm['views']:.2f}", f"{tm['calibration_captures']:.2f}", f"{t_sim:.2f}",
                      f"{t_write:.2f}", f"{size:.0f}", f"{np.median(npz):.1f}", f"{la:.1f}"])
        print(rows[-1], srows[-1], flush=True)
    t_small = []
    for seed in args.seeds:
        t0 = time.perf_counter()
        small_case(seed)
        t_small.append(time.perf_counter() - t0)

    text = "# Digital twin (batloc.sim)\n\n" + header + "\n"
    text += ("Command: `.venv/bin/python bench/bench_sim.py --seeds " + " ".join(map(str, args.seeds)) + "`\n\n"
             "Default `SimConfig()`: 8 views at stride 3 (648 x 400 rays a view), calibration captures at stride 3 "
             "(8 turntable, 14 hand-eye). Module drawn from the seed.\n\n## Cases\n\n")
    text += md_table(["seed", "kind", "cells", "stack change mm", "raw pts/view (median)", "module pts/view (median)",
                      "scan pts (merged)", "visible support pts", "median abs depth error mm (module, no flying)",
                      "flying %", "turntable boards found", "hand-eye boards found"], rows)
    text += "\n## Time (s) and size\n\n"
    text += md_table(["seed", "views", "calibration captures", "simulate_case total", "write_case", "case MB",
                      "capture .npz MB (median)", "load avg 1 min"], srows)
    text += (f"\n`small_case` (stride 8, no calibration captures): median {np.median(t_small):.2f} s "
             f"(max {np.max(t_small):.2f} s) over {len(t_small)} seeds.\n\n"
             "Times are wall-clock on a shared machine: compare them with the load average beside them.\n")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
