"""The cell service under load: jobs back to back over HTTP on 127.0.0.1, latency from the last
view's arrival to the result, and the process's memory (RSS) before and after. Writes
bench/results/service.md.

    .venv/bin/python bench/bench_service.py [--jobs 200] [--latency-jobs 20] [--max-seconds 900]

Phase 1 (``--latency-jobs``, preset B, the twin at stride 8): per job the views are PUT one by
one, then finish; the latency is finish -> result (what a cell waits after its last view).
Phase 2 (``--jobs``, preset A so it stays short, the same twin): the same, back to back, RSS
sampled every 20 jobs. Both phases run in this process (the service in a background thread),
so RSS is the service's own.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _env import machine_header, md_table  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "service.md"


def rss_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def case_bytes(seed: int, stride: int, d: Path) -> dict:
    from batloc import io
    from batloc.sim import small_case

    case = small_case(seed, stride=stride)
    io.write_mesh(d / "reference.ply", *case.reference_mesh)
    io.write_points(d / "points.csv", case.points)
    views = []
    for i, (a, c) in enumerate(case.views):
        io.write_cloud(d / f"v{i}.ply", c)
        views.append((a, (d / f"v{i}.ply").read_bytes()))
    return {"reference": (d / "reference.ply").read_bytes(), "points": (d / "points.csv").read_bytes(),
            "views": views, "calibration": {"object_to_camera": case.calibration.object_to_camera.tolist(),
                                            "camera_to_robot": case.calibration.camera_to_robot.tolist()}}


def run_job(client, module: str, case: dict, preset: str) -> dict:
    r = client.post("/v1/jobs", json={"module": module, "calibration": case["calibration"], "preset": preset})
    r.raise_for_status()
    jid = r.json()["id"]
    for a, data in case["views"]:
        client.put(f"/v1/jobs/{jid}/views/{a:g}", content=data).raise_for_status()
    t0 = time.perf_counter()
    r = client.post(f"/v1/jobs/{jid}/finish")
    lat = time.perf_counter() - t0
    d = r.json()
    return {"latency_s": lat, "http": r.status_code, "status": d.get("status", d.get("error")),
            "total_s": d.get("timings_s", {}).get("total", float("nan")),
            "pre_s": d.get("timings_s", {}).get("preprocessing", float("nan")),
            "fine_s": d.get("timings_s", {}).get("fine_registration", float("nan"))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--latency-jobs", type=int, default=20)
    ap.add_argument("--max-seconds", type=float, default=900.0, help="stop phase 2 after this long")
    args = ap.parse_args(argv)

    import httpx

    from batloc.service import Service
    from batloc.service.run import ServiceThread

    tmp = Path(tempfile.mkdtemp(prefix="batloc-bench-service-"))
    rss0 = rss_mb()
    t0 = time.perf_counter()
    svc = Service(tmp / "state")
    warm = svc.warm_up()
    st = ServiceThread(svc)
    t_start = time.perf_counter() - t0
    client = httpx.Client(base_url=st.endpoints.http_url, timeout=120)
    case = case_bytes(0, 8, tmp)
    t = time.perf_counter()
    client.put("/v1/modules/twin", files={"reference": ("reference.ply", case["reference"]),
                                          "points": ("points.csv", case["points"])}).raise_for_status()
    t_prepare = time.perf_counter() - t
    lat = [run_job(client, "twin", case, "B") for _ in range(args.latency_jobs)]
    rss1 = rss_mb()
    samples = [(0, rss1)]
    load = []
    t_load = time.perf_counter()
    for i in range(args.jobs):
        if time.perf_counter() - t_load > args.max_seconds:
            break
        load.append(run_job(client, "twin", case, "A"))
        if (i + 1) % 20 == 0:
            samples.append((i + 1, rss_mb()))
    wall = time.perf_counter() - t_load
    rss2 = rss_mb()
    alive = client.get("/v1/status").status_code == 200
    client.close()
    st.stop()

    L = np.array([r["latency_s"] for r in lat])
    T = np.array([r["total_s"] for r in lat])
    P = np.array([r["pre_s"] for r in lat])
    F = np.array([r["fine_s"] for r in lat])
    LL = np.array([r["latency_s"] for r in load])
    lines = ["# The cell service under load", "", machine_header(), "",
             "`.venv/bin/python bench/bench_service.py " + " ".join(argv or sys.argv[1:]) + "`", "",
             "## Start-up", "",
             f"- kernels compiled / loaded once at start: {warm:.2f} s (not in any job's latency); service "
             f"listening {t_start:.2f} s after start",
             f"- module type prepared (reference built once, 8-view twin pouch module, stride 8): {t_prepare:.2f} s",
             "",
             f"## Latency, last view -> result ({len(lat)} jobs, preset B, twin stride 8, 8 views)", "",
             md_table(["", "first job", "median", "P95", "max"],
                      [["finish -> result (s)", f"{L[0]:.2f}", f"{np.median(L):.2f}", f"{np.percentile(L, 95):.2f}",
                        f"{L.max():.2f}"],
                       ["of which pipeline compute (s)", f"{T[0]:.2f}", f"{np.median(T):.2f}",
                        f"{np.percentile(T, 95):.2f}", f"{T.max():.2f}"],
                       ["of which per-view preprocessing (streams with the merged= hook)", f"{P[0]:.2f}",
                        f"{np.median(P):.2f}", f"{np.percentile(P, 95):.2f}", f"{P.max():.2f}"],
                       ["of which fine registration (BCPD++)", f"{F[0]:.2f}", f"{np.median(F):.2f}",
                        f"{np.percentile(F, 95):.2f}", f"{F.max():.2f}"]]),
             "", f"Statuses: {_counts(r['status'] for r in lat)}.", "",
             f"## {len(load)} jobs back to back (preset A, the same twin)", "",
             f"- wall {wall:.1f} s ({wall / max(1, len(load)):.2f} s a job, views upload included); "
             f"finish -> result median {np.median(LL):.2f} s" if len(load) else "- no jobs ran",
             f"- statuses: {_counts(r['status'] for r in load)}; service still answering: {alive}",
             f"- RSS: {rss0:.0f} MB before the service, {rss1:.0f} MB after start-up and phase 1, "
             f"{rss2:.0f} MB after phase 2 (growth over phase 2: {rss2 - rss1:+.0f} MB)", "",
             md_table(["jobs done", "RSS (MB)"], [[str(n), f"{m:.0f}"] for n, m in samples]), ""]
    OUT.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


def _counts(it) -> str:
    from collections import Counter

    return ", ".join(f"{k}: {v}" for k, v in sorted(Counter(it).items())) or "none"


if __name__ == "__main__":
    sys.exit(main())
