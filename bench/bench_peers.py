"""Peers on identical inputs, in the same run (issue 7): what rigid-only registration costs in mm,
and how other non-rigid registrations do on the support points.

For each twin case the merged scan and the reference come from batloc's own steps 1-2, so every
method sees the same points:

- ``open3d ransac+icp (rigid)``: Open3D RANSAC on FPFH features (8 mm voxel, like ours) then
  point-to-plane ICP; support points moved rigidly.
- ``kiss-matcher (rigid)``: KISS-Matcher (pip ``kiss-matcher``) with an 8 mm voxel; support
  points moved rigidly.
- ``batloc rigid``: our coarse stage only (``--stages rigid``).
- ``batloc B``: the whole pipeline, preset B.
- ``pycpd deformable`` / ``probreg cpd nonrigid``: CPD started from our coarse pose, on 2,000
  points of each set (both are dense, O(MN) memory), normalised to unit RMS like BCPD's ``-u``.
  Neither library interpolates new points (pycpd 2.0's ``transform_point_cloud(Y)`` fails for a set
  of another size), so each support point takes the displacement of its nearest source point. probreg's BCPD is not run: on the shared
  reference data it collapsed (scale -> 0) with every setting tried (see the shared README).

    .venv/bin/python bench/bench_peers.py [--per-kind 3]   (pip install pycpd probreg first)
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _env import machine_header, md_table  # noqa: E402
from bench_pipeline import draw_case  # noqa: E402


def _ransac_icp(ref, scan, voxel=8.0):
    import open3d as o3d

    reg = o3d.pipelines.registration

    def prep(c):
        p = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.points))
        p = p.voxel_down_sample(voxel)
        p.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
        f = reg.compute_fpfh_feature(p, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))
        return p, f

    (s, fs), (d, fd) = prep(ref), prep(scan)
    r = reg.registration_ransac_based_on_feature_matching(
        s, d, fs, fd, True, 1.5 * voxel, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    icp = reg.registration_icp(s, d, 2 * voxel, r.transformation, reg.TransformationEstimationPointToPlane())
    return np.asarray(icp.transformation)


def _kiss_matcher(ref, scan, voxel=8.0, scale=10.0):
    """KISS-Matcher (rigid, its own FPFH + graph pruning + GNC). It is tuned for LiDAR maps in
    metres and refuses voxels below ~2 cm, so the mm clouds go in divided by ``scale`` (a module
    of ~25 'metres', an 8 mm voxel as 0.8)."""
    import kiss_matcher as km

    m = km.KISSMatcher(km.KISSMatcherConfig(voxel / scale))
    sol = m.estimate((ref.points / scale).astype(np.float32), (scan.points / scale).astype(np.float32))
    T = np.eye(4)
    T[:3, :3] = np.asarray(sol.rotation)
    T[:3, 3] = np.asarray(sol.translation, float).ravel() * scale
    return T


def _normalise(X, Y):
    c = X.mean(0)
    s = np.sqrt(((X - c) ** 2).sum(1).mean())
    return (X - c) / s, (Y - c) / s, c, s


def _cpd(method, ref_cam, scan, query, rng, n=2000):
    X = scan[rng.choice(len(scan), min(n, len(scan)), replace=False)]
    Y = ref_cam[rng.choice(len(ref_cam), min(n, len(ref_cam)), replace=False)]
    Xn, Yn, c, s = _normalise(X, Y)
    Qn = (query - c) / s
    if method == "pycpd":
        from pycpd import DeformableRegistration

        r = DeformableRegistration(X=Xn, Y=Yn, alpha=2.0, beta=2.0, max_iterations=100, tolerance=1e-5)
        Yd, _ = r.register()
    else:
        from probreg import cpd

        tf, _, _ = cpd.registration_cpd(Yn, Xn, tf_type_name="nonrigid", maxiter=100, tol=1e-5)
        Yd = tf.transform(Yn)
    from scipy.spatial import cKDTree

    _, j = cKDTree(Yn).query(Qn)  # neither library interpolates new points: nearest source point's motion
    Qd = Qn + (Yd - Yn)[j]
    return Qd * s + c


def main(argv=None):
    from batloc.config import get_preset
    from batloc.evaluate import Truth, point_errors
    from batloc.pipeline import acquire, localize
    from batloc.reference import build_reference
    from batloc.transforms import apply

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-kind", type=int, default=3)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "peers.md"))
    a = ap.parse_args(argv)
    header = machine_header()
    cache = Path(a.out).parent / ".cache"
    methods = ["open3d ransac+icp (rigid)", "kiss-matcher (rigid)", "batloc rigid", "batloc B", "pycpd deformable",
               "probreg cpd nonrigid"]
    res = {m: [] for m in methods}
    notes = {}
    for kind in ("pouch", "prismatic"):
        for seed in range(a.per_kind):
            case = draw_case(500 + seed, kind, 14.0)
            cfg = get_preset("B")
            ref = build_reference(case.reference_mesh, cfg.reference, cache_dir=cache)
            truth = case.truth.camera
            scan, _, _ = acquire(None, case.views, case.calibration, cfg)
            t0 = time.perf_counter()
            T = _ransac_icp(ref, scan)
            res[methods[0]].append((np.linalg.norm(apply(T, case.points.xyz) - truth, axis=1), time.perf_counter() - t0))
            try:
                t0 = time.perf_counter()
                T = _kiss_matcher(ref, scan)
                res[methods[1]].append((np.linalg.norm(apply(T, case.points.xyz) - truth, axis=1),
                                        time.perf_counter() - t0))
            except (ImportError, RuntimeError) as ex:  # a peer that cannot run is reported, not fatal
                notes[methods[1]] = f"{type(ex).__name__}: {ex}"
            for m, stages in ((methods[2], "rigid"), (methods[3], "full")):
                c = cfg.model_copy(update={"stages": stages})
                r = localize(ref, case.points, views=case.views, calibration=case.calibration, config=c)
                e = point_errors(r, Truth(case.truth.ids, {"camera": truth}), "camera").errors_mm
                res[m].append((e, r.timings_s["coarse_registration"] + r.timings_s["fine_registration"]))
            Tc = r.reference_to_camera
            for m, name in ((methods[4], "pycpd"), (methods[5], "probreg")):
                try:
                    t0 = time.perf_counter()
                    Q = _cpd(name, apply(Tc, ref.points), scan.points, apply(Tc, case.points.xyz),
                             np.random.default_rng(seed))
                    res[m].append((np.linalg.norm(Q - truth, axis=1), time.perf_counter() - t0))
                except Exception as ex:  # a peer that cannot run is reported, not fatal
                    notes[m] = f"{type(ex).__name__}: {ex}"
            print(kind, seed, {m: round(float(np.median(v[-1][0])), 2) for m, v in res.items() if v}, flush=True)
    rows = []
    t_ours = float(np.median([t for _, t in res["batloc B"]])) if res["batloc B"] else float("nan")
    for m in methods:
        if not res[m]:
            rows.append([m, "-", "-", "-", "-", "-", notes.get(m, "did not run")])
            continue
        med = [float(np.median(e)) for e, _ in res[m]]
        p95 = [float(np.percentile(e, 95)) for e, _ in res[m]]
        t_m = float(np.median([t for _, t in res[m]]))
        rows.append([m, float(np.median(med)), float(np.median(p95)), float(max(np.max(e) for e, _ in res[m])),
                     t_m, t_m / t_ours, notes.get(m, "")])
    rows.append(["probreg bcpd", "-", "-", "-", "-", "-", "not run: on the shared reference data (BCPD's own "
                 "examples) it collapsed (scale -> 0) with every setting tried, so its numbers would say "
                 "nothing about this task"])
    text = ["# Peers on identical inputs (twin, support-point error against truth)\n", header,
            f"- {a.per_kind} pouch + {a.per_kind} prismatic cases, stack change 10-20 mm; same merged scan and "
            "reference for every method; times are registration only (coarse + fine), median over cases\n",
            "- reproduce: `make bench` (installs the peers: `pip install -e .[bench]`) or "
            "`.venv/bin/python bench/bench_peers.py`\n\n",
            md_table(["method", "median mm", "P95 mm", "max mm", "time s", "time / batloc B", "note"], rows),
            "\nTime ratios are medians measured in this one run on the same inputs.\n"]
    Path(a.out).write_text("".join(text))
    print("".join(text[-1:]))


if __name__ == "__main__":
    main()
