"""The cell service under load: jobs back to back over HTTP on 127.0.0.1, latency from the last
view's arrival to the result in both job modes, and the process's memory (RSS) before and after.
Writes bench/results/service.md.

    .venv/bin/python bench/bench_service.py [--jobs 200] [--latency-jobs 20] [--view-interval-s 3]
                                            [--max-seconds 900] [--out FILE]

Phase 1 (``--latency-jobs`` per mode, preset B, the twin at stride 8, the module type prepared
with its up direction as a cell that knows how it loads its modules gives it): per job the views
are PUT one by one, then finish; the latency is finish -> result (what a cell waits after its
last view). Streaming mode gets the views ``--view-interval-s`` apart, as a table
that turns and captures between them: the speculation on the first seven runs in that time.
Exact mode gets them back to back (it does nothing between views but preprocess each).
Phase 2 (``--jobs``, preset A so it stays short, the same twin, the default mode (exact), views
back to back): RSS sampled every 20 jobs. Both phases run in this process (the service
in a background thread), so RSS is the service's own.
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
            "truth_robot": np.asarray(case.truth.robot, float),
            "views": views, "calibration": {"object_to_camera": case.calibration.object_to_camera.tolist(),
                                            "camera_to_robot": case.calibration.camera_to_robot.tolist()}}


def run_job(client, module: str, case: dict, preset: str, mode: str | None = None, interval_s: float = 0.0) -> dict:
    body = {"module": module, "calibration": case["calibration"], "preset": preset}
    if mode is not None:
        body["mode"] = mode
    r = client.post("/v1/jobs", json=body)
    r.raise_for_status()
    jid = r.json()["id"]
    for i, (a, data) in enumerate(case["views"]):
        if i and interval_s > 0:
            time.sleep(interval_s)  # the table turns to the next angle and captures
        t_put = time.perf_counter()
        client.put(f"/v1/jobs/{jid}/views/{a:g}", content=data).raise_for_status()
    t0 = time.perf_counter()
    put_s = t0 - t_put
    r = client.post(f"/v1/jobs/{jid}/finish")
    lat = time.perf_counter() - t0
    d = r.json()
    j = client.get(f"/v1/jobs/{jid}").json()
    svc = j.get("timings_s", {})
    t = d.get("timings_s", {})
    return {"latency_s": lat, "put_s": put_s, "arrival_s": put_s + lat, "http": r.status_code, "status": d.get("status", d.get("error")),
            "total_s": t.get("total", float("nan")), "pre_s": t.get("preprocessing", float("nan")),
            "fine_s": t.get("fine_registration", float("nan")), "coarse_s": t.get("coarse_registration", float("nan")),
            "queued_s": svc.get("queued", float("nan")), "spec_s": svc.get("speculation", float("nan")),
            "used": (j.get("speculation") or {}).get("used") or "-",
            "robot": [p.get("robot") for p in d.get("points", [])], "point_status": [p.get("status")
                                                                                    for p in d.get("points", [])]}


def latency_table(lat: list[dict]) -> str:
    def row(name, key):
        v = np.array([r[key] for r in lat], float)
        return [name, f"{v[0]:.2f}", f"{np.nanmedian(v):.2f}", f"{np.nanpercentile(v, 95):.2f}", f"{np.nanmax(v):.2f}"]

    return md_table(["", "first job", "median", "P95", "max"],
                    [row("finish -> result (s)", "latency_s"),
                     row("the last view's upload before it (PUT: read, preprocess, merge) (s)", "put_s"),
                     row("last view's upload started -> result (s)", "arrival_s"),
                     row("of which waiting for the worker (the speculation still running) (s)", "queued_s"),
                     row("of which pipeline compute after the wait (s)", "total_s"),
                     row("  - coarse registration (streaming: the pose check) (s)", "coarse_s"),
                     row("  - fine registration (BCPD++ and corrections) (s)", "fine_s"),
                     row("per-view preprocessing, all views (streams with the merged= hook) (s)", "pre_s")])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--latency-jobs", type=int, default=20)
    ap.add_argument("--view-interval-s", type=float, default=3.0,
                    help="seconds between views in streaming mode (the table's turn and capture)")
    ap.add_argument("--max-seconds", type=float, default=900.0, help="stop phase 2 after this long")
    ap.add_argument("--out", type=Path, default=OUT, help="the results file")
    args = ap.parse_args(argv)

    import httpx

    from batloc.service import Service
    from batloc.service.run import ServiceThread

    header = machine_header()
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
                                          "points": ("points.csv", case["points"])},
               data={"reference_up": "0,0,1"}).raise_for_status()
    t_prepare = time.perf_counter() - t
    load = {"start": os.getloadavg()}
    stream = [run_job(client, "twin", case, "B", "streaming", args.view_interval_s) for _ in range(args.latency_jobs)]
    load["after streaming"] = os.getloadavg()
    exact = [run_job(client, "twin", case, "B", "exact") for _ in range(args.latency_jobs)]
    load["after exact"] = os.getloadavg()
    rss1 = rss_mb()
    samples = [(0, rss1)]
    back = []
    t_load = time.perf_counter()
    for i in range(args.jobs):
        if time.perf_counter() - t_load > args.max_seconds:
            break
        back.append(run_job(client, "twin", case, "A"))
        if (i + 1) % 20 == 0:
            samples.append((i + 1, rss_mb()))
    wall = time.perf_counter() - t_load
    load["after phase 2"] = os.getloadavg()
    rss2 = rss_mb()
    alive = client.get("/v1/status").status_code == 200
    client.close()
    st.stop()

    truth = np.asarray(case["truth_robot"])
    agree = []
    for s_, e_ in zip(stream, exact):
        if s_["robot"] and e_["robot"] and None not in s_["robot"] and None not in e_["robot"]:
            agree.append(np.linalg.norm(np.asarray(s_["robot"]) - np.asarray(e_["robot"]), axis=1).max())
    err = {m: [float(np.median(np.linalg.norm(np.asarray(r["robot"]) - truth, axis=1))) for r in rows
               if r["robot"] and None not in r["robot"]] for m, rows in (("streaming", stream), ("exact", exact))}
    same_pts = [sum(a == b for a, b in zip(s_["point_status"], e_["point_status"])) for s_, e_ in zip(stream, exact)]
    LL = np.array([r["latency_s"] for r in back])
    loads = "; ".join(f"{k} {v[0]:.2f} / {v[1]:.2f} / {v[2]:.2f}" for k, v in load.items())
    lines = ["# The cell service under load", "", header, f"- load average (1 / 5 / 15 min): {loads}", "",
             "`.venv/bin/python bench/bench_service.py " + " ".join(argv or sys.argv[1:]) + "`", "",
             "## Start-up", "",
             f"- kernels compiled / loaded once at start: {warm:.2f} s (not in any job's latency); service "
             f"listening {t_start:.2f} s after start",
             f"- module type prepared (reference built once, 8-view twin pouch module, stride 8, up given): "
             f"{t_prepare:.2f} s",
             "",
             f"## Latency, last view -> result ({len(stream)} jobs per mode, preset B, twin stride 8, 8 views)", "",
             f"### Streaming: views {args.view_interval_s:g} s apart", "",
             latency_table(stream),
             f"Speculation on the first 7 views (runs between views): median "
             f"{np.nanmedian([r['spec_s'] for r in stream]):.2f} s; used: {_counts(r['used'] for r in stream)}. "
             f"Statuses: {_counts(r['status'] for r in stream)}.", "",
             "### Exact: views back to back", "",
             latency_table(exact),
             f"Statuses: {_counts(r['status'] for r in exact)}.", "",
             f"### Streaming against exact (the same {len(agree)} pairs of jobs)", "",
             f"- largest support-point difference, robot frame: median {np.median(agree):.3f} mm, max "
             f"{np.max(agree):.3f} mm over {len(agree)} pairs" if agree else "- no pair with coordinates",
             f"- point statuses equal: {min(same_pts, default=0)}-{max(same_pts, default=0)} of "
             f"{len(stream[0]['point_status']) if stream else 0} per pair",
             f"- median error against the twin's truth: streaming {np.median(err['streaming']):.3f} mm, exact "
             f"{np.median(err['exact']):.3f} mm" if err["streaming"] and err["exact"] else "- no errors", "",
             f"## {len(back)} jobs back to back (preset A, the same twin, default mode, views back to back)", "",
             f"- wall {wall:.1f} s ({wall / max(1, len(back)):.2f} s a job, views upload included); "
             f"finish -> result median {np.median(LL):.2f} s; speculation used: {_counts(r['used'] for r in back)}"
             if len(back) else "- no jobs ran",
             f"- statuses: {_counts(r['status'] for r in back)}; service still answering: {alive}",
             f"- RSS: {rss0:.0f} MB before the service, {rss1:.0f} MB after start-up and phase 1, "
             f"{rss2:.0f} MB after phase 2 (growth over phase 2: {rss2 - rss1:+.0f} MB)", "",
             md_table(["jobs done", "RSS (MB)"], [[str(n), f"{m:.0f}"] for n, m in samples]), ""]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


def _counts(it) -> str:
    from collections import Counter

    return ", ".join(f"{k}: {v}" for k, v in sorted(Counter(it).items())) or "none"


if __name__ == "__main__":
    sys.exit(main())
