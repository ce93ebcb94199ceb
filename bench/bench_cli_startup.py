"""End-to-end start-up of the ``batloc`` command: ``batloc --version`` and ``batloc bcpd`` on fish2d.

Each command runs ``--reps`` times as a fresh subprocess (interpreter start, imports, the run,
exit), commands interleaved; the table gives the median and min wall time. With
``BATLOC_PEER_BCPD`` (path of the original program's binary) the original's fish2d run is timed
in the same loop, and with ``--baseline-src DIR`` (another checkout's ``src``, e.g. from
``git archive``) the same batloc commands from that tree, interleaved, for a before/after.

    .venv/bin/python bench/bench_cli_startup.py [--reps 5] [--out FILE]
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
from _env import machine_header, md_table  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("BATLOC_SHARED_DATA", REPO.parent / "shared" / "data")) / "bcpd_reference"
FISH = ["-w0.0", "-b2.0", "-l2.0", "-g3.0", "-c1e-6", "-n500"]


def commands(tmp: Path, baseline: str | None) -> dict[str, tuple[list[str], str]]:
    """label -> (command, PYTHONPATH)."""
    batloc = [sys.executable, "-c", "import sys; from batloc.cli import entry; sys.argv[0] = 'batloc'; entry()"]
    fx, fy = str(DATA / "fish2d" / "fish-x.txt"), str(DATA / "fish2d" / "fish-y.txt")
    src = str(REPO / "src")
    cmds = {"python -c pass (interpreter floor)": ([sys.executable, "-c", "pass"], src)}
    for tag, path in [("", src)] + ([("baseline: ", baseline)] if baseline else []):
        cmds[f"{tag}batloc --version"] = (batloc + ["--version"], path)
        cmds[f"{tag}batloc bcpd fish2d"] = (batloc + ["bcpd", "-x", fx, "-y", fy, *FISH, "--out",
                                                      str(tmp / "y.txt")], path)
    peer = os.environ.get("BATLOC_PEER_BCPD")
    if peer and Path(peer).is_file():
        cmds["original bcpd fish2d"] = ([peer, "-x", fx, "-y", fy, *FISH, "-q", "-W", f"-o{tmp}/peer_"], src)
    else:
        print("original: peer not built (set BATLOC_PEER_BCPD)", file=sys.stderr)
    return cmds


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "cli_startup.md"))
    ap.add_argument("--label", default="", help="a note for the title")
    ap.add_argument("--baseline-src", default=None, help="another tree's src/ to time interleaved")
    a = ap.parse_args(argv)
    header = machine_header()
    with tempfile.TemporaryDirectory() as td:
        cmds = commands(Path(td), a.baseline_src)
        times = {k: [] for k in cmds}
        for c, path in cmds.values():  # warm-up (numba cache, page cache)
            subprocess.run(c, env=dict(os.environ, PYTHONPATH=path), capture_output=True, check=True)
        for _ in range(a.reps):
            for k, (c, path) in cmds.items():
                t0 = time.perf_counter()
                subprocess.run(c, env=dict(os.environ, PYTHONPATH=path), capture_output=True, check=True)
                times[k].append(time.perf_counter() - t0)
    rows = [[k, float(np.median(v)), float(np.min(v)), len(v)] for k, v in times.items()]
    la = os.getloadavg()
    text = (f"# `batloc` CLI start-up, end to end {a.label}\n\n" + header +
            f"- load average at end: {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f}\n"
            f"- each command a fresh subprocess, interleaved, after one warm-up run; command: "
            f"`bench/bench_cli_startup.py --reps {a.reps}"
            f"{' --baseline-src ' + a.baseline_src if a.baseline_src else ''}`\n\n"
            + md_table(["command", "median s", "min s", "runs"], rows))
    Path(a.out).write_text(text)
    print(text)


if __name__ == "__main__":
    main()
