"""Table 2's stage split at preset B, before and after a change of the fine stage, side by side.

The same Table 2 cases (bench_pipeline's twin draws: pouch and prismatic modules, ~14 mm stack
change) run through ``batloc.localize`` at preset B in long-lived worker processes, one per code
version: ``before`` imports the package from a git worktree of ``--before`` (made in a temp
folder and removed after), ``after`` from this checkout, and ``after, 1 core`` is this checkout
pinned to one core (``taskset``), which says what the second core brings. Runs are interleaved
(repetition, case, then the versions in an order that alternates between repetitions), each
worker warms up on the first case first (compiled kernels, reference cache), and every run
records the load average. Times are the pipeline's own ``timings_s`` (wall, compute only) and the
worker's CPU seconds over the run; errors are the support points' against truth (robot frame),
which must not change.

    .venv/bin/python bench/bench_fine_stage.py [--per-kind 5] [--reps 3] [--before 04a357b]
    .venv/bin/python bench/bench_fine_stage.py --campaign 7777:0,1,5,9 --before 6d02c8f --out FILE

Writes bench/results/fine_stage.md (and fine_stage.json with every run). ``--campaign SEED:I,J,...``
runs fault-campaign cases instead (:func:`batloc.campaign.draw_case`: other module families,
fixtures, CAD export frames, missing views) as a campaign runs them, with the placement found
(no up given) and the fixture given where the case says so; their inputs must be good ones.
"""
from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _env import machine_header, md_table  # noqa: E402

STAGES = ("preprocessing", "merging", "coarse_registration", "fine_registration", "total")
#: issue 17's baseline: main before the fine-stage work
BASELINE = "04a357b"
DEFAULT_OUT = str(HERE / "results" / "fine_stage.md")


def worker() -> int:
    """Read case pickle paths from stdin, run preset B on each, answer one JSON line each."""
    from batloc.config import get_preset, with_reference_up
    from batloc.evaluate import Truth, point_errors
    from batloc.pipeline import localize
    from batloc.reference import build_reference

    refs = {}
    for line in sys.stdin:
        path, cache = line.strip().split("\t")
        case = pickle.loads(Path(path).read_bytes())
        cfg = get_preset("B")
        kw = {}
        if isinstance(case, dict):  # a campaign case (--campaign): its views, fixture, placement found
            kw["fixture"] = case["fixture"]
            views, case = case["views"], case["case"]
        else:
            cfg = with_reference_up(cfg, np.asarray(case.reference_to_object)[:3, :3].T @ [0.0, 0.0, 1.0])
            views = case.views
        key = (path, cache)
        if key not in refs:
            refs[key] = build_reference(case.reference_mesh, cfg.reference, cache_dir=Path(cache))
        load = os.getloadavg()[0]
        c0 = time.process_time()
        res = localize(refs[key], case.points, views=views, calibration=case.calibration, config=cfg, **kw)
        cpu = time.process_time() - c0
        truth = Truth(case.truth.ids, {"camera": case.truth.camera, "robot": case.truth.robot})
        e = point_errors(res, truth, "robot", estimated=True).errors_mm
        print(json.dumps({
            "status": res.status, "timings": {k: float(res.timings_s.get(k, 0.0)) for k in STAGES}, "cpu_s": cpu,
            "load": load, "errors_mm": [float(x) for x in e], "fine_iterations": res.quality.get("fine_iterations"),
        }), flush=True)
    return 0


class Worker:
    """One code version in its own process (``PYTHONPATH`` = its ``src``; optionally one core)."""

    def __init__(self, label: str, src: Path, cores: str | None):
        env = dict(os.environ, PYTHONPATH=str(src))
        cmd = [sys.executable, str(Path(__file__).resolve()), "--worker"]
        if cores is not None:
            if shutil.which("taskset") is None:
                raise SystemExit("taskset not found: run without --one-core")
            cmd = ["taskset", "-c", cores] + cmd
        self.label = label
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, text=True)

    def run(self, case_path: Path, cache: Path) -> dict:
        self.proc.stdin.write(f"{case_path}\t{cache}\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"worker {self.label!r} died (exit {self.proc.wait()})")
        return json.loads(line)

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=60)


def _stats(errs):
    e = np.asarray(errs)
    return float(np.median(e)), float(np.percentile(e, 95)), float(e.max())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-kind", type=int, default=5, help="cases per module kind (seeds 100, 101, ...)")
    ap.add_argument("--reps", type=int, default=3, help="interleaved repetitions (medians over them)")
    ap.add_argument("--before", default=BASELINE, help="git revision of the 'before' code")
    ap.add_argument("--no-one-core", action="store_true", help="skip the 'after, 1 core' runs")
    ap.add_argument("--stack-change", type=float, default=14.0)
    ap.add_argument("--campaign", default=None, metavar="SEED:I,J,...",
                    help="fault-campaign cases (good inputs only) instead of Table 2's")
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        return worker()
    if a.per_kind < 1 or a.reps < 1:
        print("bench_fine_stage: --per-kind and --reps must be at least 1", file=sys.stderr)
        return 2
    from bench_pipeline import draw_case

    picks = None
    if a.campaign is not None:
        try:
            seed_s, idx_s = a.campaign.split(":")
            picks = (int(seed_s), [int(i) for i in idx_s.split(",")])
        except ValueError:
            print(f"bench_fine_stage: --campaign {a.campaign!r} must look like 7777:0,1,5", file=sys.stderr)
            return 2
    repo = HERE.parent
    rev = subprocess.run(["git", "rev-parse", "--short", a.before], cwd=repo, capture_output=True, text=True)
    if rev.returncode:
        print(f"bench_fine_stage: --before {a.before!r} is not a git revision here", file=sys.stderr)
        return 2
    header = machine_header()
    tmp = Path(tempfile.mkdtemp(prefix="bench_fine_stage_"))
    base_tree = tmp / "before"
    subprocess.run(["git", "worktree", "add", "--detach", str(base_tree), a.before], cwd=repo, check=True,
                   capture_output=True)
    t_start = time.perf_counter()
    try:
        cases = []
        if picks is not None:
            for i in picks[1]:
                name, obj = _campaign_case(picks[0], i)
                p = tmp / f"campaign_{i}.pkl"
                p.write_bytes(pickle.dumps(obj))
                cases.append((name, i, p))
        else:
            for kind in ("pouch", "prismatic"):
                for seed in range(100, 100 + a.per_kind):
                    p = tmp / f"{kind}_{seed}.pkl"
                    p.write_bytes(pickle.dumps(draw_case(seed, kind, a.stack_change)))
                    cases.append((kind, seed, p))
        variants = [("before", base_tree / "src", None), ("after", repo / "src", None)]
        if not a.no_one_core and len(os.sched_getaffinity(0)) > 1:
            variants.append(("after, 1 core", repo / "src", str(min(os.sched_getaffinity(0)))))
        workers = [Worker(label, src, cores) for label, src, cores in variants]
        caches = {w.label: tmp / f"cache_{i}" for i, w in enumerate(workers)}
        for w in workers:  # warm-up: compiled kernels, the reference cache
            w.run(cases[0][2], caches[w.label])
        runs = []
        for rep in range(a.reps):
            for kind, seed, p in cases:
                order = workers if rep % 2 == 0 else workers[::-1]
                for w in order:
                    r = w.run(p, caches[w.label])
                    r.update(variant=w.label, kind=kind, seed=seed, rep=rep)
                    runs.append(r)
                    print(f"rep {rep} {kind:9s} {seed} {w.label:14s} {r['status']:8s} fine "
                          f"{r['timings']['fine_registration']:.2f} s, total {r['timings']['total']:.2f} s, "
                          f"load {r['load']:.1f}", flush=True)
        for w in workers:
            w.close()
    finally:
        subprocess.run(["git", "worktree", "remove", "--force", str(base_tree)], cwd=repo, capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    wall = time.perf_counter() - t_start
    labels = [v[0] for v in variants]
    text = _report(runs, labels, cases, a, rev.stdout.strip(), header, wall)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    out.with_suffix(".json").write_text(json.dumps(runs, indent=1))
    print(text)
    return 0


def _campaign_case(seed: int, index: int):
    """Campaign case ``(seed, index)`` as the campaign simulates it: (variant name, the worker's dict)."""
    from batloc import campaign

    spec = campaign.draw_case(seed, index)
    if spec.bad_input != "none":
        raise SystemExit(f"bench_fine_stage: campaign case {seed}/{index} has a wrong input ({spec.bad_input}); "
                         "pick good ones")
    case = campaign.simulate_spec(spec)
    views = [v for k, v in enumerate(case.views) if k not in spec.dropped_views]
    name = spec.variant + ("+fixture" if spec.fixture_given else "")
    return name, {"case": case, "views": views, "fixture": case.fixture_mesh if spec.fixture_given else None}


def _report(runs, labels, cases, a, before_rev, header, wall) -> str:
    def sel(label, kind=None, seed=None):
        return [r for r in runs if r["variant"] == label and (kind is None or (r["kind"], r["seed"]) == (kind, seed))]

    # per case and version: the median over repetitions of each stage
    per = {(lab, k, s): {st: float(np.median([r["timings"][st] for r in sel(lab, k, s)])) for st in STAGES}
           | {"cpu_s": float(np.median([r["cpu_s"] for r in sel(lab, k, s)]))}
           for lab in labels for k, s, _ in cases}
    summary = []
    for lab in labels:
        rows = [per[(lab, k, s)] for k, s, _ in cases]
        acc = [_stats(sel(lab, k, s)[0]["errors_mm"]) for k, s, _ in cases]
        statuses = [sel(lab, k, s)[0]["status"] for k, s, _ in cases]
        ratio = [per[(labels[0], k, s)]["fine_registration"] / per[(lab, k, s)]["fine_registration"] for k, s, _ in cases]
        summary.append([lab] + [float(np.median([r[st] for r in rows])) for st in STAGES]
                       + [float(np.median([r["cpu_s"] for r in rows])), float(np.median(ratio)),
                          f"{statuses.count('ok')}/{len(statuses) - statuses.count('rejected')}/{len(statuses)}",
                          float(np.median([x[0] for x in acc])), float(np.median([x[1] for x in acc])),
                          float(np.max([x[2] for x in acc]))])
    every = []
    for k, s, _ in cases:
        for lab in labels:
            r0 = sel(lab, k, s)
            med, p95, mx = _stats(r0[0]["errors_mm"])
            ref = np.asarray(sel(labels[0], k, s)[0]["errors_mm"])
            diffs = max(float(np.max(np.abs(np.asarray(r["errors_mm"]) - ref))) for r in r0)
            every.append([k, s, lab, r0[0]["status"], r0[0]["fine_iterations"]]
                         + [per[(lab, k, s)][st] for st in STAGES]
                         + [per[(labels[0], k, s)]["fine_registration"] / per[(lab, k, s)]["fine_registration"],
                            med, p95, mx, diffs])
    loads = [r["load"] for r in runs]
    changed = [(k, s) for k, s, _ in cases if len({sel(lab, k, s)[0]["status"] for lab in labels}) > 1]
    worst = max(row[-1] for row in every)
    text = ["# Fine stage at preset B, before and after, side by side (issue 17)\n", header,
            f"- before: {before_rev} (a git worktree of it, imported by its own worker process); after: this "
            "checkout; 'after, 1 core': this checkout pinned to one core by taskset\n",
            (f"- cases: fault campaign {a.campaign} (batloc.campaign.draw_case; the seed column is the case's "
             "index), preset B, placement found (no up given), the fixture given where the case gives it, its "
             "missing views left out\n") if a.campaign else
            (f"- cases: Table 2's, {a.per_kind} pouch + {a.per_kind} prismatic (bench_pipeline's draws, seeds 100+, "
             f"~{a.stack_change:.0f} mm stack change), preset B with the up direction given, as in table2.md\n"),
            f"- {a.reps} repetitions interleaved (repetition, case, then the versions in alternating order), after "
            "one warm-up run per worker; times are the medians over repetitions of the pipeline's own stage times "
            "(wall, compute only), then the median over cases; CPU s: the worker's CPU time over the whole run "
            "(both threads)\n",
            f"- load average (1 min) during the runs: median {np.median(loads):.2f}, range {min(loads):.2f} to "
            f"{max(loads):.2f} (a shared 2-core machine: the ratios, measured interleaved, matter more than the "
            "absolute times)\n",
            "- reproduce: `.venv/bin/python bench/bench_fine_stage.py "
            + (f"--campaign {a.campaign}" if a.campaign else f"--per-kind {a.per_kind}")
            + f" --reps {a.reps}" + (" --no-one-core" if a.no_one_core else "") + f" --before {a.before}"
            + ("" if a.out == DEFAULT_OUT else f" --out {a.out}")
            + f"` ({wall / 60:.1f} min)\n",
            "\n## Stage split (medians over cases)\n",
            md_table(["version", "preprocessing s", "merging s", "coarse s", "fine s", "total s", "CPU s",
                      "fine: before / this (median over cases)", "ok / not rejected / cases", "median mm", "P95 mm",
                      "max mm (worst case)"], summary),
            f"\nStatuses changed between versions: {', '.join(f'{k} {s}' for k, s in changed) if changed else 'none'}. "
            f"Largest change of any support point's error between versions: {worst:.2g} mm.\n",
            "\n## Every case (medians over repetitions)\n",
            md_table(["kind", "seed", "version", "status", "BCPD loops", "prep s", "merge s", "coarse s", "fine s",
                      "total s", "fine: before / this", "median mm", "P95 mm", "max mm",
                      "max |error change| mm"], every)]
    return "".join(text)


if __name__ == "__main__":
    sys.exit(main())
