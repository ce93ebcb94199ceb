"""Scaling (issue 7): each stage's time and peak memory against input size, with the fitted
growth exponent (time ~ size^k, least squares in log-log).

- acquisition (preprocessing + merging) against the raw points of 8 views (camera stride 8..1);
- coarse stage against the merged scan size (same sweep);
- fine stage (BCPD++) against the number of registered points (1k..20k);
- the along-stack correction against the model points it uses (15k..120k).

Peak memory is the peak of NumPy (Python-heap) allocations during the stage, from tracemalloc in a
second run of the stage; Open3D's and numba's own C buffers are not in it.

    .venv/bin/python bench/bench_scaling.py
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _env import machine_header, md_table  # noqa: E402


def measure(fn):
    """(result, seconds, peak MB): timed in a plain run, then run again under tracemalloc, which
    sees every NumPy allocation (not Open3D's or numba's own C buffers) and would slow the timing."""
    import tracemalloc

    t0 = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t0
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return out, dt, peak / 2**20


def exponent(x, y) -> float:
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def main():
    from batloc.acquisition import merge_views
    from batloc.config import get_preset
    from batloc.pipeline import warm_up
    from batloc.reference import build_reference
    from batloc.registration.coarse import coarse_register
    from batloc.registration.fine import fine_register
    from batloc.sim import SimConfig, simulate_case
    from batloc.transforms import apply

    header = machine_header()
    warm_up()
    cfg = get_preset("B")
    rows_a, rows_f = [], []
    base = None
    for stride in (8, 6, 4, 3, 2, 1):
        case = simulate_case(7, kind="pouch", config=SimConfig(stride=stride, calibration_captures=False))
        raw = sum(len(c) for _, c in case.views)
        o2c = case.calibration.object_to_camera
        res, t_acq, m_acq = measure(lambda: merge_views(case.views, o2c, cfg.preprocess))
        ref = build_reference(case.reference_mesh, cfg.reference, cache_dir=Path(__file__).parent / "results" / ".cache")
        co, t_co, m_co = measure(lambda: coarse_register(ref, res.cloud, cfg.coarse, up_camera=o2c[:3, 2]))
        rows_a.append([stride, raw, len(res.cloud), t_acq, m_acq, t_co, m_co])
        print(rows_a[-1], flush=True)
        if stride == 3:
            base = (case, ref, res.cloud, co.reference_to_camera)
    case, ref, scan, T = base
    for n in (1000, 2000, 5000, 10000, 20000):
        fc = cfg.fine.model_copy(update={"n_points": n})
        _, t_f, m_f = measure(lambda: fine_register(apply(T, ref.points), scan.points, apply(T, case.points.xyz), fc,
                                                    reference_normals=ref.normals @ T[:3, :3].T,
                                                    scan_normals=scan.normals))
        rows_f.append([n, t_f, m_f])
        print(rows_f[-1], flush=True)
    from scipy.spatial import cKDTree

    from batloc.registration.stack import refine_along_stack

    fine = fine_register(apply(T, ref.points), scan.points, apply(T, case.points.xyz), cfg.fine,
                         reference_normals=ref.normals @ T[:3, :3].T, scan_normals=scan.normals).fine
    axis = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
    tree = cKDTree(scan.points)
    rows_s = []
    for m in (15000, 30000, 60000, 120000):
        sub = np.random.default_rng(0).choice(len(ref.points), min(m, len(ref.points)), replace=False)
        moved = fine.deformation.transform(apply(T, ref.points[sub]))
        scfg = cfg.stack.model_copy(update={"max_model_points": m})
        _, t_s, m_s = measure(lambda: refine_along_stack(moved, ref.normals[sub] @ T[:3, :3].T, scan.points,
                                                         scan.normals, axis, fine.query_deformed, scfg, tree))
        rows_s.append([len(sub), t_s, m_s])
        print(rows_s[-1], flush=True)
    ks = exponent([r[0] for r in rows_s], [r[1] for r in rows_s])
    ka = exponent([r[1] for r in rows_a], [r[3] for r in rows_a])
    kc = exponent([r[2] for r in rows_a], [r[5] for r in rows_a])
    kf = exponent([r[0] for r in rows_f], [r[1] for r in rows_f])
    text = ["# Scaling: time and peak memory against input size\n", header,
            "- reproduce: `.venv/bin/python bench/bench_scaling.py`; one pouch module (twin seed 7), preset B "
            "settings; peak memory = peak NumPy allocations during the stage (tracemalloc; Open3D's and numba's "
            "own buffers not included)\n\n",
            "## Acquisition and coarse stage against the raw points (8 views)\n",
            md_table(["camera stride", "raw points (8 views)", "merged points", "acquisition s", "acquisition MB",
                      "coarse s", "coarse MB"], rows_a),
            f"\nGrowth exponents: acquisition time ~ raw^{ka:.2f}; coarse time ~ merged^{kc:.2f} (the coarse "
            "stage works on an 8 mm voxel grid, so it barely grows).\n",
            "\n## Fine stage against the registered points\n",
            md_table(["BCPD++ points", "fine s", "fine MB"], rows_f),
            f"\nGrowth exponent: fine time ~ n^{kf:.2f} (KD-tree E-step and Nystrom: no M x N matrix).\n",
            "\n## Along-stack correction against the model points it uses (default 60,000)\n",
            md_table(["model points", "stack s", "stack MB"], rows_s),
            f"\nGrowth exponent: ~ m^{ks:.2f} (KD-tree matching; the knots' normal equations are tiny).\n"]
    out = Path(__file__).parent / "results" / "scaling.md"
    out.write_text("".join(text))
    print("".join(text[-7:]))


if __name__ == "__main__":
    main()
