"""Large inputs (issue 8): a 20M-point scan through the CLI must not exhaust memory.

Simulates a case (``batloc simulate``), blows its merged scan up to ``--points`` points (each
point repeated with 0.1 mm jitter, normals kept) in a binary PLY, and runs
``batloc localize --scan`` on it in a child process: wall time, the child's peak resident memory
(getrusage), exit code and the accuracy against truth. A header that declares more than
``batloc.io.MAX_CLOUD_POINTS`` is refused before any data is read (also timed).

    .venv/bin/python bench/bench_large_input.py [--points 20000000]

Writes bench/results/large_input.md.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _env import machine_header, md_table  # noqa: E402


def run_child(args) -> tuple[int, float, float, str]:
    """Exit code, wall s, peak RSS of the child in MB, last stderr line."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "batloc", *args], capture_output=True, text=True)
    wall = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    # ru_maxrss of children is the max over all waited-for children so far
    tail = (p.stderr.strip().splitlines() or [""])[-1]
    return p.returncode, wall, max(peak, before) / 1024.0, tail


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=20_000_000)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "large_input.md"))
    a = ap.parse_args(argv)
    from batloc import io
    from batloc.evaluate import read_truth

    header = machine_header()
    rows = []
    with tempfile.TemporaryDirectory(prefix="batloc_large_") as td:
        td = Path(td)
        case = td / "case"
        subprocess.run([sys.executable, "-m", "batloc", "simulate", str(case), "--seed", "3"], check=True,
                       capture_output=True)
        scan = io.read_cloud(case / "scan.ply")
        rng = np.random.default_rng(0)
        reps = int(np.ceil(a.points / len(scan)))
        idx = np.tile(np.arange(len(scan)), reps)[: a.points]
        big = scan.points[idx].astype(np.float32) + rng.normal(0, 0.1, (a.points, 3)).astype(np.float32)
        nrm = None if scan.normals is None else scan.normals[idx].astype(np.float32)
        path = td / "big.ply"
        _write_ply_f32(path, big, nrm)
        del big, nrm, idx
        size_mb = path.stat().st_size / 2**20
        out = td / "result.json"
        code, wall, rss, tail = run_child(["localize", "--reference", str(case / "reference.stl"),
                                           "--points", str(case / "points.csv"), "--scan", str(path),
                                           "--calibration", str(case / "calibration.json"), "--out", str(out)])
        err = ""
        if out.exists():
            res = json.loads(out.read_text())
            truth = read_truth(case / "truth.csv")
            cam = {p["id"]: p.get("camera") for p in res["points"]}
            if all(v is not None for v in cam.values()):
                e = np.array([np.linalg.norm(np.subtract(cam[i], truth.frames["camera"][k]))
                              for k, i in enumerate(truth.ids)])
                err = f"{np.median(e):.2f} / {e.max():.2f}"
            status = res["status"]
        else:
            status = "no result"
        rows.append([f"{a.points:,}", f"{size_mb:.0f}", code, status, f"{wall:.1f}", f"{rss:.0f}", err])
        # a header declaring more than the limit: refused before reading
        huge = td / "huge.ply"
        huge.write_text("ply\nformat binary_little_endian 1.0\nelement vertex "
                        f"{io.MAX_CLOUD_POINTS + 1}\nproperty float x\nproperty float y\nproperty float z\n"
                        "end_header\n")
        code2, wall2, _, tail2 = run_child(["localize", "--reference", str(case / "reference.stl"),
                                            "--points", str(case / "points.csv"), "--scan", str(huge),
                                            "--out", str(td / "r2.json")])
        rows.append([f"{io.MAX_CLOUD_POINTS + 1:,} (header only)", "0", code2, tail2[:90], f"{wall2:.1f}", "-", ""])
    text = ["# Large inputs\n", header,
            f"- `batloc localize --scan` on a simulated scan blown up to {a.points:,} points (float32 binary PLY "
            "with normals); peak RSS of the child process (getrusage)\n",
            f"- reproduce: `.venv/bin/python bench/bench_large_input.py --points {a.points}`\n\n",
            md_table(["points", "file MB", "exit", "status / message", "wall s", "peak RSS MB",
                      "median / max error mm (camera)"], rows),
            "\nThe scan is voxel-downsampled as it is read into the preprocessing (the first step), so memory "
            "grows with the file, not with what follows it.\n"]
    Path(a.out).write_text("".join(text))
    print("".join(text))


def _write_ply_f32(path: Path, pts: np.ndarray, nrm: np.ndarray | None) -> None:
    props = "property float x\nproperty float y\nproperty float z\n"
    cols = [pts]
    if nrm is not None:
        props += "property float nx\nproperty float ny\nproperty float nz\n"
        cols.append(nrm)
    with open(path, "wb") as f:
        f.write(f"ply\nformat binary_little_endian 1.0\nelement vertex {len(pts)}\n{props}end_header\n".encode())
        np.hstack(cols).astype("<f4").tofile(f)


if __name__ == "__main__":
    main()
