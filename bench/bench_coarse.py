"""Coarse stage (FPFH + TEASER++ + flip check + ICP) on the digital twin.

Undeformed modules (thickness tolerance 0, no bulge) at 8 seeds (random yaw and offset on the
table, pouch and prismatic alternating): error against the true ``reference_to_camera`` and
the time of each part; the same with the reference features precomputed (one reference meets
many scans); deformed modules (the twin's default deformation): error against the rigid
placement (approximate by a few mm at the stack ends, since the module is deformed); and
Open3D's RANSAC on the same FPFH correspondences for comparison.

Writes bench/results/teaser_coarse.md.  Run: ``.venv/bin/python bench/bench_coarse.py [--stride S]``
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batloc.io import write_text_atomic  # noqa: E402
from batloc.reference import build_reference  # noqa: E402
from batloc.registration.coarse import CoarseConfig, coarse_register  # noqa: E402
from batloc.registration.features import compute_features, match_features  # noqa: E402
from batloc.sim import SimConfig, simulate_case  # noqa: E402
from batloc.transforms import rotation_error_deg, translation_error  # noqa: E402

from _env import machine_header, md_table  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "teaser_coarse.md"


def _case(seed: int, stride: int, deformed: bool):
    kw = {} if deformed else {"thickness_tolerance": 0.0, "bulge_mm": (0.0, 0.0)}
    cfg = SimConfig(calibration_captures=False, stride=stride, **kw)
    case = simulate_case(seed, config=cfg, kind="pouch" if seed % 2 == 0 else "prismatic")
    ref = build_reference(case.reference_mesh, cache_dir=None)
    o2c = case.calibration.object_to_camera
    yaw = float(np.degrees(np.arctan2(case.reference_to_object[1, 0], case.reference_to_object[0, 0])))
    return case, ref, o2c @ case.reference_to_object, o2c[:3, 2], yaw


def _ransac(ref, scan, cfg: CoarseConfig):
    """Open3D RANSAC on the same FPFH correspondences (no flip check, same ICP afterwards)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    fr = compute_features(ref, cfg.features)
    fs = compute_features(scan, cfg.features)
    c = match_features(fr, fs, cfg.features)
    t0 = time.perf_counter()
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fr.points))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(fs.points))
    corr = o3d.utility.Vector2iVector(np.stack([c.src_idx, c.dst_idx], 1).astype(np.int32))
    d = cfg.noise_bound_factor * cfg.features.voxel_mm * 1.5
    res = reg.registration_ransac_based_on_correspondence(
        src, dst, corr, d, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    T = np.asarray(res.transformation)
    dt = time.perf_counter() - t0
    from batloc.registration.coarse import _refine, _to_o3d

    T_icp = _refine(_to_o3d(fr.points, fr.normals), _to_o3d(fs.points, fs.normals), T, cfg,
                    cfg.features.voxel_mm)
    return T, T_icp, dt


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--stride", type=int, default=3, help="twin camera stride (3 = the twin's default)")
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args()
    cfg = CoarseConfig()
    header = machine_header()
    rows, rows_cached, rows_def, rows_ransac = [], [], [], []
    warm = None
    for seed in range(args.seeds):
        case, ref, T, up, yaw = _case(seed, args.stride, deformed=False)
        if warm is None:  # first call in the process loads the compiled kernels: time it apart
            t0 = time.perf_counter()
            coarse_register(ref, case.scan, cfg, up_camera=up)
            warm = time.perf_counter() - t0
        r = coarse_register(ref, case.scan, cfg, up_camera=up)
        er, et = rotation_error_deg(r.reference_to_camera, T), translation_error(r.reference_to_camera, T)
        tm = r.timings
        rows.append([seed, case.module.n_cells, f"{yaw:.0f}", len(ref), len(case.scan), er, et,
                     "yes" if er < 1 and et < 1 else "NO", r.n_correspondences, r.max_clique_size,
                     r.n_inliers, r.flip_margin, r.chosen, tm["features"], tm["matching"], tm["teaser"],
                     tm["refine"], tm["total"]])
        f_ref = compute_features(ref, cfg.features)
        rc = coarse_register(ref, case.scan, cfg, up_camera=up, reference_features=f_ref)
        rows_cached.append([seed, rotation_error_deg(rc.reference_to_camera, T),
                            translation_error(rc.reference_to_camera, T), rc.timings["total"]])
        Tr, Tri, tr = _ransac(ref, case.scan, cfg)
        er_i, et_i = rotation_error_deg(Tri, T), translation_error(Tri, T)
        rows_ransac.append([seed, rotation_error_deg(Tr, T), translation_error(Tr, T), tr, er_i, et_i,
                            "yes" if er_i < 1 and et_i < 1 else "NO",
                            rotation_error_deg(r.teaser.transform, T), translation_error(r.teaser.transform, T),
                            r.teaser.timings["total"], er, et])
        case_d, ref_d, T_d, up_d, _ = _case(seed, args.stride, deformed=True)
        rd = coarse_register(ref_d, case_d.scan, cfg, up_camera=up_d)
        rows_def.append([seed, rotation_error_deg(rd.reference_to_camera, T_d),
                         translation_error(rd.reference_to_camera, T_d), rd.flip_margin, rd.fit_rmse_mm,
                         float(np.abs(case_d.points_deformed - case_d.points.xyz).max())])
        print(f"seed {seed}: {er:.3f} deg {et:.3f} mm total {tm['total']:.3f} s", flush=True)

    R = np.array([[r[5], r[6], r[17]] for r in rows])
    ok = int(sum(r[7] == "yes" for r in rows))
    med = np.median(np.array([r[13:18] for r in rows], dtype=float), axis=0)
    text = ["# Coarse stage on the digital twin (bench/bench_coarse.py)\n", header,
            f"- twin: camera stride {args.stride}, {args.seeds} seeds (pouch on even, prismatic on odd seeds), "
            "random yaw and offset per seed; reference = batloc.reference.build_reference(CAD)\n",
            f"- config: CoarseConfig() defaults: voxel {cfg.features.voxel_mm} mm, FPFH radius "
            f"{cfg.features.feature_radius_factor * cfg.features.voxel_mm:.0f} mm (max_nn {cfg.features.max_nn_feature}), "
            f"mutual NN, cap {cfg.features.max_correspondences}, noise bound {cfg.noise_bound_factor * cfg.features.voxel_mm:.0f} mm, "
            f"clique {cfg.teaser.clique} (limit {cfg.teaser.clique_time_limit_s} s), upright prior (tilt <= {cfg.max_tilt_deg} deg), "
            f"flip check, point-to-plane ICP\n",
            f"- first call in a process (loads the numba kernels from cache, Open3D set-up): {warm:.3f} s (not in the table)\n",
            f"- load average at end: {os.getloadavg()[0]:.2f}\n",
            "\n## Undeformed modules: error vs the true reference_to_camera\n\n",
            f"**{ok}/{len(rows)} correct** (rotation < 1 deg and translation < 1 mm); "
            f"max rotation error {R[:, 0].max():.3f} deg, max translation error {R[:, 1].max():.3f} mm; "
            f"median total {np.median(R[:, 2]):.3f} s (max {R[:, 2].max():.3f} s); median per part: features "
            f"{med[0]:.3f}, matching {med[1]:.3f}, TEASER++ {med[2]:.3f}, flip check + ICP {med[3]:.3f} s.\n\n",
            md_table(["seed", "cells", "yaw deg", "ref pts", "scan pts", "rot err deg", "t err mm", "ok",
                      "corr", "clique", "inliers", "flip margin", "chosen", "features s", "matching s",
                      "teaser s", "refine s", "total s"], rows),
            "\n## With the reference features precomputed (one reference, many scans)\n\n",
            f"median total {np.median([r[3] for r in rows_cached]):.3f} s\n\n",
            md_table(["seed", "rot err deg", "t err mm", "total s"], rows_cached),
            "\n## Open3D RANSAC on the same correspondences vs TEASER++\n\n",
            "RANSAC: registration_ransac_based_on_correspondence, 3-point samples, edge-length 0.9 and distance "
            "checkers, 100000 iterations, confidence 0.999, then the same point-to-plane ICP (no flip check, no "
            "upright prior). TEASER++ columns: the chosen hypothesis before ICP (noise bound 8 mm, so only a "
            "coarse pose) and the final coarse_register result.\n\n",
            md_table(["seed", "RANSAC rot deg", "RANSAC t mm", "RANSAC s", "RANSAC+ICP rot deg", "RANSAC+ICP t mm",
                      "RANSAC+ICP ok", "TEASER++ rot deg", "TEASER++ t mm", "TEASER++ s", "final rot deg",
                      "final t mm"], rows_ransac),
            "\n## Deformed modules (twin default deformation): error vs the rigid placement\n\n",
            "The module is deformed (cells swell, faces bulge), so the rigid truth is only approximate; "
            "the last column is the largest true displacement of a support point by the deformation.\n\n",
            md_table(["seed", "rot err deg", "t err mm", "flip margin", "fit rmse mm", "max deformation mm"], rows_def)]
    OUT.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(OUT, "".join(text))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
