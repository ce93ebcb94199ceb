"""Campaign throughput against the number of Dask workers (issue 16, item 4).

Runs the same cases (campaign seed, indices 0..N-1, the up direction given) once per worker
count on a LocalCluster of this machine, each into a fresh JSON-lines file, and reports cases per
minute (cluster start-up included and apart). On a machine with C cores, more than C workers
only shows the overhead; what a cluster of K machines would give is extrapolated from the
per-case time, and written down with its assumption.

Writes bench/results/campaign_throughput.md.
Run: ``.venv/bin/python bench/bench_campaign_throughput.py [--cases 8] [--workers 1,2,4] [--seed 31337]``
(``--quick``: 2 cases, workers 1,2, the small twin; for the smoke test).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _env import machine_header  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=8)
    ap.add_argument("--workers", default="1,2,4", help="comma-separated worker counts")
    ap.add_argument("--seed", type=int, default=31337)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "campaign_throughput.md"))
    a = ap.parse_args(argv)
    from batloc.campaign import available_cores, read_records, run_campaign

    n = 2 if a.quick else a.cases
    counts = [1, 2] if a.quick else [int(w) for w in a.workers.split(",")]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        # fill the reference cache first, so that no measured run builds references the others reuse
        run_campaign(n, a.seed, Path(tmp) / "warm.jsonl", workers=max(counts), small=a.quick, cache_dir=cache)
        for k in counts:
            out = Path(tmp) / f"w{k}.jsonl"
            t0 = time.perf_counter()
            summary = run_campaign(n, a.seed, out, workers=k, small=a.quick, cache_dir=cache)
            t_all = time.perf_counter() - t0
            recs = read_records(out)
            per_case = [r["timings_s"]["total"] for r in recs if "timings_s" in r]
            rows.append((k, t_all, n / t_all * 60.0, statistics.median(per_case) if per_case else float("nan"),
                         dict(summary.tally)))
            print(f"{k} workers: {n} cases in {t_all:.1f} s ({n / t_all * 60.0:.2f} cases/min)", file=sys.stderr)
    base = rows[0][2]
    cores = available_cores()
    lines = [
        "# Campaign throughput against Dask workers (bench/bench_campaign_throughput.py)\n\n", machine_header(),
        f"- {n} cases per run (campaign seed {a.seed}, indices 0..{n - 1}, up given, preset B"
        f"{', small twin' if a.quick else ''}), the same cases for every worker count; a LocalCluster of "
        f"this machine ({cores} cores), one process per worker, one thread each; the reference cache "
        "is filled by a warm-up run first (not reported), so no measured run builds references\n",
        f"- reproduce: `.venv/bin/python bench/bench_campaign_throughput.py --cases {n} --workers "
        f"{','.join(map(str, counts))} --seed {a.seed}`\n\n",
        "| workers | wall s (cluster start-up included) | cases / min | vs 1 worker | median case s (in its worker) | "
        "verdicts |\n",
        "|---|---|---|---|---|---|\n",
    ]
    for k, t_all, cpm, med, counts_k in rows:
        lines.append(f"| {k} | {t_all:.1f} | {cpm:.2f} | {cpm / base:.2f} | {med:.1f} | "
                     f"{', '.join(f'{v} {c}' for v, c in sorted(counts_k.items()) if c)} |\n")
    best = max(rows, key=lambda r: r[2])
    lines.append(
        f"\nOn a cluster of K machines with C cores each, cases are independent and generated on the "
        f"workers (nothing but the case index is shipped, one JSON line comes back), so throughput "
        f"scales with K x C as long as each worker has a core: about {best[2] / max(1, min(best[0], cores)):.2f} "
        f"cases per minute per core measured here, so K machines of 8 cores would give about "
        f"{best[2] / max(1, min(best[0], cores)) * 8:.0f} x K cases per minute (per-core speed as this "
        "VM's; the first run on each machine also builds and caches the references). Workers beyond "
        "the cores only add overhead.\n")
    Path(a.out).write_text("".join(lines))
    print(f"wrote {a.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    raise SystemExit(main())
