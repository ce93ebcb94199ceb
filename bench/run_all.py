"""``make bench``: rerun every benchmark in turn (each writes its own bench/results/ file).

    .venv/bin/python bench/run_all.py [--quick] [--only NAME ...]

The default set takes roughly 40 minutes on a quiet 2-core machine; ``--quick`` cuts the
slowest ones down (fewer seeds and cases) to a few minutes. Run it on a quiet machine: every
file records the load average, and time ratios are measured within one run.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

#: name -> (full arguments, quick arguments)
BENCHES = {
    "sim": ([], ["--seeds", "0", "1"]),
    "acquisition": ([], ["--seeds", "0", "--reps", "2", "--dense-stride", "0"]),
    "calibration": ([], ["--seeds", "2"]),
    "teaser": ([], ["--quick", "--trials", "1", "--repeats", "3"]),
    "coarse": ([], ["--seeds", "4"]),
    "bcpd": ([], ["--quick", "--reps", "1"]),
    "fine": ([], ["--seeds", "0", "1", "--sweep", "2000", "6500", "10000"]),
    "pipeline": ([], ["--per-kind", "2"]),
    "fine_stage": ([], ["--per-kind", "1", "--reps", "1", "--no-one-core"]),
    "peers": ([], ["--per-kind", "1"]),
    "scaling": ([], []),
    "robustness": ([], ["--modules", "2"]),
    "fault_campaign": ([], ["--cases", "30"]),
    "fault_campaign_heldout": (["--seed", "2028", "--out", str(HERE / "results" / "fault_campaign_heldout.md")],
                               ["--cases", "30", "--seed", "2028", "--out",
                                str(HERE / "results" / "fault_campaign_heldout.md")]),
    "fit_uncertainty": ([], ["--seeds", "300-301"]),
    "large_input": ([], ["--points", "2000000"]),
    "cad": ([], []),
    "variants": ([], ["--seeds", "1", "--variants", "pouch_vertical_jaws_random,prismatic_horizontal_jaws_random"]),
    "engagement": ([], []),
    "only": ([], ["--quick"]),
    "campaign_throughput": ([], ["--quick"]),
    "scan_views": ([], ["--seeds", "0"]),
    "bcpd_side_by_side": ([], ["--reps", "1", "--only", "fish2d", "monkey2000 dense gauss"]),
    "bcpd_threads": ([], ["--reps", "1", "--only", "monkey2000 dense gauss"]),
    "cli_startup": ([], ["--reps", "3"]),
    "service": ([], ["--jobs", "20", "--latency-jobs", "5", "--max-seconds", "300"]),
    "asymmetry": ([], ["--reps", "1"]),
    "stack_axis_survey": ([], ["--per-kind", "2"]),
}
#: benchmarks whose script is not bench_NAME.py
SCRIPTS = {"fault_campaign": "fault_campaign.py", "fault_campaign_heldout": "fault_campaign.py",
           "fit_uncertainty": "fit_uncertainty.py", "stack_axis_survey": "stack_axis_survey.py"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", nargs="+", choices=sorted(BENCHES))
    a = ap.parse_args(argv)
    failed = []
    for name, (full, quick) in BENCHES.items():
        if a.only and name not in a.only:
            continue
        script = HERE / SCRIPTS.get(name, f"bench_{name}.py")
        t0 = time.perf_counter()
        print(f"== {name}: {script.name} {' '.join(quick if a.quick else full)}", flush=True)
        rc = subprocess.call([sys.executable, str(script), *(quick if a.quick else full)])
        print(f"== {name}: exit {rc} in {time.perf_counter() - t0:.0f} s", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print("failed: " + ", ".join(failed), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
