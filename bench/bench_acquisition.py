"""Steps 1 and 2 on the digital twin: per-stage time and accuracy of preprocessing + merging, the
order of the per-view filters, an Open3D baseline in the same run, and the reference model's hidden
point removal against ray casting. Writes bench/results/acquisition.md.

    .venv/bin/python bench/bench_acquisition.py [--seeds 0 1] [--reps 5]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batloc.acquisition import Merger, PreprocessConfig  # noqa: E402
from batloc.io import Cloud  # noqa: E402
from batloc.reference import (  # noqa: E402
    ReferenceConfig,
    build_reference,
    reference_viewpoints,
    sample_mesh,
    visible_mask,
    winding_is_outward,
)
from batloc.sim import SimConfig, simulate_case  # noqa: E402
from batloc.transforms import apply, rot_z  # noqa: E402

from _env import machine_header, md_table  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "acquisition.md"
COLD: dict = {}  # the first Merger of the process pays the one-time load of the compiled kernels and Open3D


def _scene(V, F):
    import open3d as o3d

    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(np.asarray(V, np.float32), np.asarray(F, np.uint32))
    return s


def accuracy(case, cloud: Cloud) -> dict:
    """Merged cloud vs truth: true surface, true merge, leftovers, coverage, normals."""
    import open3d as o3d

    P = cloud.points
    V, F = case.deformed_mesh
    scene = _scene(apply(case.reference_to_camera, V), F)
    ans = scene.compute_closest_points(o3d.core.Tensor(P.astype(np.float32)))
    d_surf = np.linalg.norm(ans["points"].numpy() - P, axis=1)
    cos = np.einsum("ij,ij->i", cloud.normals, ans["primitive_normals"].numpy())
    d_merge, _ = cKDTree(case.scan.points).query(P)
    raw = np.concatenate([apply(case.view_to_camera0(a), c.points) for a, c in case.views])
    is_mod = np.concatenate(case.view_is_module)
    flying = np.concatenate(case.view_flying)
    _, i = cKDTree(raw).query(P)
    d_cov, _ = cKDTree(P).query(case.scan.points[~np.concatenate([f[m] for f, m in zip(case.view_flying,
                                                                                           case.view_is_module)])])
    return {"points": len(P), "surf_mean": float(d_surf.mean()), "surf_p95": float(np.percentile(d_surf, 95)),
            "off1": int((d_surf > 1.0).sum()),
            "merge_mean": float(d_merge.mean()), "background": int((~is_mod[i]).sum()),
            "flying": int(flying[i].sum()), "coverage2": float(np.mean(d_cov < 2.0)),
            "normal_deg": float(np.degrees(np.arccos(np.clip(np.median(cos), -1, 1))))}


def run_ours(case, cfg: PreprocessConfig) -> tuple[dict, object]:
    """One streaming merge: per-stage wall times, latency and process CPU time."""
    c0 = time.process_time()
    m = Merger(case.object_to_camera, cfg)
    for a, c in case.views:
        m.add_view(c, a)
    res = m.finish()
    cpu = time.process_time() - c0
    COLD.setdefault("warm_up", res.timings_s["warm_up"])
    return {**res.timings_s, "total": res.timings_s["preprocessing"] + res.timings_s["merging"],
            "latency": res.time_left_after_last_view_s, "cpu": cpu}, res


def run_open3d(case, cfg: PreprocessConfig) -> tuple[dict, Cloud]:
    """The textbook Open3D chain per view (crop as ours, SOR, normals, voxel), then merge voxel and
    Open3D DBSCAN on all points: the same steps with the library's own filters."""
    import open3d as o3d

    from batloc.acquisition import crop_mask

    T = case.object_to_camera
    t0 = time.perf_counter()
    pts, nrm = [], []
    for a, c in case.views:
        m, _, _ = crop_mask(c.points, T, cfg)
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(c.points[m]))
        pcd, _ = pcd.remove_statistical_outlier(cfg.sor_neighbors, cfg.sor_std_ratio)
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.sor_neighbors + 1))
        pcd.orient_normals_towards_camera_location(np.zeros(3))
        pcd = pcd.voxel_down_sample(cfg.voxel_mm)
        pcd.transform(T @ rot_z(-a) @ np.linalg.inv(T))
        pts.append(np.asarray(pcd.points))
        nrm.append(np.asarray(pcd.normals))
    t1 = time.perf_counter()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(pts)))
    pcd.normals = o3d.utility.Vector3dVector(np.concatenate(nrm))
    pcd = pcd.voxel_down_sample(cfg.merge_voxel_mm)
    lab = np.asarray(pcd.cluster_dbscan(2.0 * cfg.merge_voxel_mm * 1.5, 4))
    keep = lab == np.argmax(np.bincount(lab[lab >= 0]))
    P = np.asarray(pcd.points)[keep]
    N = np.asarray(pcd.normals)[keep]
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    t2 = time.perf_counter()
    return {"preprocessing": t1 - t0, "merging": t2 - t1, "total": t2 - t0}, Cloud(P, N)


def interleaved(case, configs: dict, reps: int) -> dict:
    """Median timings of every pipeline, the repetitions interleaved (ours, ours, Open3D, ours, ...) so
    that load changes on the shared machine hit all alike; a first round warms up."""
    runs = {name: [] for name in (*configs, "Open3D filters")}
    last = {}
    for r in range(reps + 1):
        for name, cfg in configs.items():
            t, last[name] = run_ours(case, cfg)
            if r:
                runs[name].append(t)
        t, last["Open3D filters"] = run_open3d(case, configs[next(iter(configs))])
        if r:
            runs["Open3D filters"].append(t)
    return {name: ({k: float(np.median([row[k] for row in rows])) for k in rows[0]}, last[name])
            for name, rows in runs.items()}


def reference_rows(case) -> tuple[list, list]:
    V, F = case.reference_mesh
    r2o, T_oc = case.reference_to_object, case.object_to_camera
    twin_eyes = [apply(np.linalg.inv(r2o) @ rot_z(-a) @ np.linalg.inv(T_oc), np.zeros((1, 3)))[0]
                 for a, _ in case.views]
    sign = winding_is_outward(V, F)
    rows, build = [], []
    for spacing in (2.0, 1.0):
        base = ReferenceConfig(spacing_mm=spacing)
        t0 = time.perf_counter()
        P, N = sample_mesh(V, F, base)
        t_sample = time.perf_counter() - t0
        N = N * (sign or 1)
        # truth: exact ray casting from the twin's own cameras (tests/test_reference.py checks this
        # ray caster against an independent one)
        truth, _, _ = visible_mask(P, N, np.array(twin_eyes), ReferenceConfig(visibility="raycast"),
                                   outward=True, mesh=(V, F))
        variants = [("hpr", 100.0), ("hpr", 1000.0), ("hpr", 10000.0), ("raycast", 0.0)]
        if spacing != 2.0:
            variants = [("hpr", base.hpr_radius_factor), ("raycast", 0.0)]
        for how, fac in variants:
            cfg = ReferenceConfig(spacing_mm=spacing, visibility=how, hpr_radius_factor=fac or 1.0)
            t1 = time.perf_counter()
            vis, _, _ = visible_mask(P, N, reference_viewpoints(V, cfg), cfg, outward=bool(sign), mesh=(V, F))
            t_hpr = time.perf_counter() - t1
            rows.append([spacing, how if how == "raycast" else f"hpr x{fac:g}", len(P), int(vis.sum()),
                         float(vis.mean()), float(truth[vis].mean()), float(vis[truth].mean()), t_sample, t_hpr])
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            t2 = time.perf_counter()
            ref = build_reference((V, F), base, cache_dir=tmp)
            t3 = time.perf_counter()
            build_reference((V, F), base, cache_dir=tmp)
            t4 = time.perf_counter()
        build.append([spacing, len(ref), t3 - t2, t4 - t3])
    return rows, build


def order_note(time_rows, acc_rows) -> str:
    """One sentence on the two filter orders in the densest case (CPU and outliers, from the tables)."""
    dense = [r for r in time_rows if "stride 2" in r[0] or "stride 1" in r[0]]
    if len(dense) < 2:
        return ""
    t_fast, t_slow = dense[0][11], dense[1][11]
    acc = [r for r in acc_rows if r[0] == dense[0][0]]
    a_fast, a_slow = acc[0], acc[1]
    return (f"In the denser case ({dense[0][0]}) downsampling first takes {t_fast:.2f} s CPU instead of "
            f"{t_slow:.2f} s ({1 - t_fast / t_slow:.0%} less); its mean distance to the true surface is "
            f"{a_fast[3]:.3f} vs {a_slow[3]:.3f} mm and {a_fast[5] / a_fast[2]:.2%} vs {a_slow[5] / a_slow[2]:.2%} "
            "of its points lie over 1 mm off (more flying pixels survive an outlier filter that sees voxel "
            "centroids): a small loss next to the noise, for the time saved.")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--kinds", nargs="+", default=["prismatic", "pouch"], help="module kind per seed (cycled)")
    ap.add_argument("--dense-stride", type=int, default=2, help="an extra, denser case (0: none) where the "
                    "1 mm voxel really thins the views, for the filter-order comparison")
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args(argv)
    header = machine_header()
    la0 = os.getloadavg()
    sim_cfg = SimConfig(calibration_captures=False)
    cases = [simulate_case(s, None, sim_cfg, kind=args.kinds[i % len(args.kinds)]) for i, s in enumerate(args.seeds)]
    if args.dense_stride:
        cases.append(simulate_case(args.seeds[0], None, SimConfig(calibration_captures=False,
                                                                  stride=args.dense_stride),
                                   kind=args.kinds[0]))
    fast = PreprocessConfig()
    slow = PreprocessConfig(order="filter_first")
    time_rows, acc_rows, count_rows, ratio_rows = [], [], [], []
    for case in cases:
        raw = [len(c) for _, c in case.views]
        label = (f"seed {case.seed} ({case.module.kind}, stride {case.config.stride}, "
                 f"{np.mean(raw) / 1e3:.0f}k raw/view)")
        out = interleaved(case, {"ours, downsample first": fast, "ours, filter first": slow}, args.reps)
        for name, (med, res) in out.items():
            if name == "Open3D filters":
                time_rows.append([label, name, "", "", "", med["preprocessing"], "", "", med["merging"],
                                  med["total"], "", ""])
                cloud = res
            else:
                time_rows.append([label, name, med["crop"], med["downsample"], med["outliers_normals"],
                                  med["preprocessing"], med["transform"] + med["homogenise"], med["dbscan"],
                                  med["merging"], med["total"], med["latency"], med["cpu"]])
                cloud = res.cloud
            a = accuracy(case, cloud)
            acc_rows.append([label, name, a["points"], a["surf_mean"], a["surf_p95"], a["off1"], a["merge_mean"],
                             a["background"], a["flying"], a["coverage2"], a["normal_deg"]])
        res = out["ours, downsample first"][1]
        n = res.n_points
        count_rows.append([label, n["raw"], n["cropped"], n["downsampled"], n["inliers"], n["merged"],
                           n["homogenised"], n["module"], res.n_clusters])
        ratio_rows.append([label, out["Open3D filters"][0]["total"] / out["ours, downsample first"][0]["total"]])
    ref_rows, build_rows = reference_rows(cases[0])
    la1 = os.getloadavg()
    sigma = sim_cfg.depth_noise_mm
    md = ["# Steps 1 and 2: acquisition, merging and the reference model\n", header,
          f"- load average at the end: {la1[0]:.2f} / {la1[1]:.2f} / {la1[2]:.2f}\n",
          f"- command: `.venv/bin/python bench/bench_acquisition.py --seeds {' '.join(map(str, args.seeds))} "
          f"--reps {args.reps}`\n",
          f"- twin: `simulate_case(seed, SimConfig(calibration_captures=False), kind=...)`: stride {sim_cfg.stride} "
          f"(plus one case at stride {args.dense_stride} where the voxel thins the views), "
          f"{sim_cfg.n_views} views, depth noise {sigma} mm (growing at oblique incidence), "
          f"{sim_cfg.flying_pixel_fraction:.0%} flying pixels\n",
          "- config: `PreprocessConfig()` defaults (voxel 1 mm, SOR k=10 / 2 sigma, merge voxel 1 mm, "
          "DBSCAN on 3 mm voxels, eps 6 mm)\n",
          "\n## Time per stage (s, median of the repetitions; wall clock unless `cpu`)\n",
          "Goal: preprocessing + merging under 1 s for 8 views of ~185k raw points (the paper: 2.0 s on "
          "8 cores). `latency` = time left after the last view arrives (its preprocessing + the merge), "
          "what a turntable cell waits when views are processed while the table turns. `cpu` = process "
          "CPU time of the whole merge (all threads).\n\n",
          md_table(["case", "pipeline", "crop", "voxel", "SOR+normals", "preprocessing", "transform+homogenise",
                    "DBSCAN", "merging", "total", "latency", "cpu"], time_rows),
          "\nFilter order: `downsample first` = crop, 1 mm voxel, then SOR + normals on the voxel centroids; "
          "`filter first` = crop, SOR + normals on every cropped return, then the voxel (normals averaged). At "
          "stride 3 the returns are ~1.2 mm apart, so the 1 mm voxel barely thins them and both orders cost "
          "and score the same. " + order_note(time_rows, acc_rows) + "\n"
          f"\nOne-time cost per process, not in the table: the first `Merger` loads the compiled kernels "
          f"in {COLD.get('warm_up', float('nan')):.2f} s here (`timings_s['warm_up']`; Open3D was already "
          "imported by the twin, add ~1 s in a fresh process), before any view arrives; the table's runs "
          "are warm.\n"
          "\nOpen3D baseline / ours (total wall time, repetitions interleaved in one run): " +
          ", ".join(f"{r[0]}: {r[1]:.2f}x" for r in ratio_rows) + "\n",
          "\n## Accuracy against the twin's truth\n",
          "`surface` = distance (mm) to the true deformed surface; `> 1 mm off` = points farther than 1 mm from it; `vs true merge` = mean nearest distance to the "
          "twin's merged module returns (noisy; the issue's measure); `background` / `flying` = result points "
          "whose nearest raw return is table/clamp or a flying pixel; `coverage` = share of the true merge "
          "(flying pixels excluded) within 2 mm of the result; `normal` = median angle to the true normal.\n\n",
          md_table(["case", "pipeline", "points", "surface mean", "surface p95", "> 1 mm off", "vs true merge",
                    "background", "flying", "coverage", "normal (deg)"], acc_rows),
          "\n## Points per stage (ours, downsample first; summed over views)\n\n",
          md_table(["case", "raw", "cropped", "voxel", "SOR inliers", "merged", "homogenised", "module",
                    "clusters"], count_rows),
          "\n## Reference model: hidden point removal vs ray casting\n",
          "Samples of the CAD mesh; visibility from the configured viewpoints (8 at 30 deg elevation, 700 mm, "
          "plus the top) with back-face culling (the mesh's winding is consistent): HPR (Katz et al. 2007, "
          "Open3D; `xF` = spherical-flip radius F x the cloud diameter) or exact ray casting on the CAD mesh. "
          "Truth: exact ray casting from the twin's own camera positions (its elevation and the module's yaw "
          "and offset differ from the configured ones), returns up to 85 deg incidence. `precision` = kept "
          "points the camera sees; `recall` = seen points kept. The CAD holds inner faces (cell against cell), "
          "which explains the low kept share.\n\n",
          md_table(["spacing (mm)", "visibility", "samples", "kept", "kept share", "precision", "recall",
                    "sampling (s)", "visibility (s)"], ref_rows),
          "\nBuild and cache (default config but the spacing):\n\n",
          md_table(["spacing (mm)", "points", "build (s)", "cache hit (s)"], build_rows)]
    OUT.parent.mkdir(parents=True, exist_ok=True)
    from batloc.io import write_text_atomic

    write_text_atomic(OUT, "".join(md))
    print("".join(md))
    print(f"load before {la0}, after {la1}", file=sys.stderr)


if __name__ == "__main__":
    main()
