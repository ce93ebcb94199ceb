"""The coarse stage's asymmetry check (issue 15 item 4): the reference KD-trees built once per call.

``registration.coarse.asymmetry_scores`` scores two rigid poses on the points where they differ;
it needs a KD-tree over the reference points and one over its self-ICP's subsample. The coarse
stage (and the decision on the deformed models) scores several pairs on the same points, and
built both trees for every pair; now they are built once per call (``ReferenceTrees``).

One twin case whose placement is searched (no ``reference_up``: every resting orientation, so
the upside-down rivals go through the check): ``coarse_register`` as ``localize`` calls it, a few
times, timing the whole stage and the time spent in ``asymmetry_scores``. With ``--compare SRC``
the same runs alternate with runs on another source tree (``PYTHONPATH=SRC``, e.g. a checkout of
the previous commit's ``src``), in subprocesses, and the Markdown table goes to
bench/results/asymmetry_trees.md.

Run: ``.venv/bin/python bench/bench_asymmetry.py --compare /path/to/old/src [--reps 3]``
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
OUT = HERE / "results" / "asymmetry_trees.md"


def measure(seed: int, kind: str, reps: int) -> dict:
    """Coarse-stage timings on one twin case, in this process's batloc."""
    import numpy as np

    import batloc.registration.coarse as coarse
    from batloc.acquisition import preprocess_scan
    from batloc.reference import build_reference
    from batloc.sim import SimConfig, simulate_case

    case = simulate_case(seed, config=SimConfig(calibration_captures=False), kind=kind)
    ref = build_reference(case.reference_mesh, cache_dir=None)
    o2c = case.calibration.object_to_camera
    scan = preprocess_scan(case.scan, object_to_camera=o2c).cloud
    places = [(c.up, ref.visible[k]) for k, c in enumerate(ref.candidates)]
    spent = {"s": 0.0, "pairs": 0}
    inner = coarse.asymmetry_scores

    def timed(*a, **k):
        t0 = time.perf_counter()
        try:
            return inner(*a, **k)
        finally:
            spent["s"] += time.perf_counter() - t0
            spent["pairs"] += 1

    coarse.asymmetry_scores = timed
    from scipy.spatial import cKDTree

    tree = cKDTree(scan.points)
    coarse.coarse_register(ref, scan, placements=places, scan_tree=tree, up_camera=o2c[:3, 2].copy())  # warm-up
    rows = []
    for _ in range(reps):
        spent.update(s=0.0, pairs=0)
        t0 = time.perf_counter()
        res = coarse.coarse_register(ref, scan, placements=places, scan_tree=tree, up_camera=o2c[:3, 2].copy())
        rows.append({"coarse_s": time.perf_counter() - t0, "asymmetry_s": spent["s"], "pairs": spent["pairs"],
                     "pose": np.asarray(res.reference_to_camera).tolist(), "margin": float(res.flip_margin)})
    return {"rows": rows}


def _run(src: Path | None, seed: int, kind: str, reps: int) -> dict:
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = str(src)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--seed", str(seed), "--kind", kind, "--reps", str(reps),
           "--json"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--kind", default="pouch", choices=["pouch", "prismatic"])
    ap.add_argument("--reps", type=int, default=3, help="timed coarse_register calls per process")
    ap.add_argument("--rounds", type=int, default=3, help="with --compare: alternating process pairs")
    ap.add_argument("--compare", type=Path, default=None, help="the other source tree (its src folder)")
    ap.add_argument("--json", action="store_true", help="print this tree's measurement as one JSON line")
    ap.add_argument("--note", default="", help="with --compare: a line under the table (which commits ran)")
    args = ap.parse_args()
    if args.json or args.compare is None:
        print(json.dumps(measure(args.seed, args.kind, args.reps)))
        return
    from _env import machine_header, md_table

    here_src = HERE.parent / "src"
    runs: dict[str, list] = {"before": [], "after": []}
    loads = [os.getloadavg()[0]]
    for _ in range(args.rounds):
        runs["before"] += _run(args.compare, args.seed, args.kind, args.reps)["rows"]
        runs["after"] += _run(here_src, args.seed, args.kind, args.reps)["rows"]
        loads.append(os.getloadavg()[0])
    same_pose = all(a["pose"] == b["pose"] and a["margin"] == b["margin"]
                    for a, b in zip(runs["before"], runs["after"]))

    def med(k, which):
        v = [r[k] for r in runs[which]]
        return f"{statistics.median(v):.3f} ({min(v):.3f}-{max(v):.3f})"

    names = {"before": f"before ({args.compare})", "after": f"after ({here_src})"}
    rows = [[names[w], med("coarse_s", w), med("asymmetry_s", w), str(runs[w][0]["pairs"]), str(len(runs[w]))]
            for w in ("before", "after")]
    text = (f"# Asymmetry check: reference KD-trees built once per call\n\n{machine_header()}\n"
            f"Twin case {args.kind} seed {args.seed}, placement searched (every resting orientation). "
            f"`coarse_register` as `localize` calls it, {args.reps} timed calls per process after a warm-up, "
            f"{args.rounds} before/after process pairs alternating; medians (min-max). Load (1 min) during "
            "the runs: "
            f"{min(loads):.1f}-{max(loads):.1f}.\n\n"
            + md_table(["code", "coarse stage (s)", "in asymmetry_scores (s)", "pairs scored", "calls"], rows)
            + (f"\n{args.note}\n" if args.note else "")
            + f"\nSame pose and flip margin in every call, before and after: {same_pose}.\n\n"
            f"Reproduce: `.venv/bin/python bench/bench_asymmetry.py --compare OLD/src --seed {args.seed} "
            f"--kind {args.kind}`\n")
    from batloc.io import write_text_atomic

    write_text_atomic(OUT, text)
    print(text)


if __name__ == "__main__":
    main()
