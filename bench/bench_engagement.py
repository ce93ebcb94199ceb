"""Normals and milling paths on the digital twin (issue 13 items 1-2): writes bench/results/engagement.md.

For 4 twin cases (batloc.sim.small_case, stride 4, reference up given as +z like a cell that
knows how it loads its modules) it measures, over the ``ok`` support points, the angle between
the true deformed normal (``case.truth.normal_robot``) and

- the fitted field's normal (``J^-T n``, what the result gives),
- the CAD normal posed rigidly (``R n``),
- a plane fitted to the scan within 3 mm of the located point (PCA),

and, along every path, the largest sample spacing (robot frame) and each sample's distance to
where the twin puts its reference point on the deformed module (``case.deform``).

    PYTHONPATH=src python bench/bench_engagement.py
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))

CASES = [(5, "pouch"), (2, "pouch"), (11, "prismatic"), (6, "prismatic")]


def angle_deg(a, b):
    c = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def scan_normals(scan_cam, at_cam, ref_normals, radius=3.0):
    tree = cKDTree(scan_cam)
    out = np.full(at_cam.shape, np.nan)
    for i, ix in enumerate(tree.query_ball_point(at_cam, radius)):
        if len(ix) < 5:
            continue
        Q = scan_cam[ix] - scan_cam[ix].mean(axis=0)
        n = np.linalg.eigh(Q.T @ Q)[1][:, 0]
        out[i] = n if n @ ref_normals[i] >= 0 else -n
    return out


def main() -> None:
    from _upright import upright

    from batloc.pipeline import _support_normals, localize
    from batloc.reference import build_reference
    from batloc.sim import small_case
    from batloc.transforms import apply

    from _env import machine_header

    cfg = upright(spacing_mm=3.0)
    rows, all_err = [], {"field": [], "rigid": [], "scan": []}
    path_rows, all_path = [], []
    for seed, kind in CASES:
        t0 = time.perf_counter()
        case = small_case(seed, kind=kind, stride=4)
        ref = build_reference(case.reference_mesh, cfg.reference)
        res = localize(ref, case.points, views=case.views, calibration=case.calibration, config=cfg)
        P = res.points
        ok = P.ok
        c2r = np.asarray(case.camera_to_robot)
        true_n = case.truth.normal_robot
        T = res.reference_to_camera
        rigid_cam = _support_normals(case.points, ref) @ T[:3, :3].T
        rigid_rob = rigid_cam @ c2r[:3, :3].T
        scan_cam = scan_normals(res.extras["scan"].points, P.camera, P.normal_camera)
        scan_rob = scan_cam @ c2r[:3, :3].T
        errs = {"field": angle_deg(P.normal_robot[ok], true_n[ok]), "rigid": angle_deg(rigid_rob[ok], true_n[ok])}
        s = angle_deg(scan_rob[ok], true_n[ok])
        errs["scan"] = s[np.isfinite(s)]
        for k in all_err:
            all_err[k].append(errs[k])
        rows.append((seed, kind, res.status, int(ok.sum()), len(ok),
                     *[(np.median(errs[k]), np.percentile(errs[k], 95)) for k in ("field", "rigid", "scan")],
                     time.perf_counter() - t0))
        E = c2r @ case.object_to_camera @ case.reference_to_object
        for p in res.paths:
            gap = np.linalg.norm(np.diff(p.robot, axis=0), axis=1)
            e = np.linalg.norm(p.robot - apply(E, case.deform(p.reference)), axis=1)
            okp = p.ok
            all_path.append(e[okp])
            path_rows.append((seed, kind, p.name, len(p.ids), len(p.status), int(okp.sum()), float(gap.max()),
                              float(np.median(e[okp])) if okp.any() else float("nan"),
                              float(e[okp].max()) if okp.any() else float("nan"), len(p.flags)))
        print(f"case {seed} {kind}: {res.status}, {time.perf_counter() - t0:.1f} s", flush=True)

    def mp(x):
        return f"{np.median(x):.2f} / {np.percentile(x, 95):.2f}"

    lines = ["# Normals and milling paths on the twin (issue 13, items 1-2)", "", machine_header(), "",
             "`PYTHONPATH=src python bench/bench_engagement.py`: 4 cases, `small_case(seed, kind, stride=4)`, "
             "preset B, reference spacing 3 mm, reference up given. Angle errors against the twin's true deformed "
             "normal, over the `ok` support points, degrees (median / P95).", "",
             "| case | status | ok points | field J^-T n | CAD R n (rigid) | scan PCA 3 mm | s |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r[0]} {r[1]} | {r[2]} | {r[3]}/{r[4]} | {r[5][0]:.2f} / {r[5][1]:.2f} | "
                     f"{r[6][0]:.2f} / {r[6][1]:.2f} | {r[7][0]:.2f} / {r[7][1]:.2f} | {r[8]:.1f} |")
    cat = {k: np.concatenate(v) for k, v in all_err.items()}
    lines += [f"| **all** | | {len(cat['field'])} | **{mp(cat['field'])}** | {mp(cat['rigid'])} | "
              f"{mp(cat['scan'])} | |", "",
              "## Paths", "",
              "Sample error: distance (robot frame) from each `ok` sample to the twin's deformed position of the "
              "same reference point (`case.deform`), mm.", "",
              "| case | path | support points | samples | ok samples | max spacing mm | error median | error max "
              "| flags |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in path_rows:
        lines.append(f"| {r[0]} {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]} | {r[6]:.2f} | {r[7]:.3f} | "
                     f"{r[8]:.3f} | {r[9]} |")
    pe = np.concatenate(all_path)
    lines += ["", f"All paths: {len(path_rows)}, largest spacing {max(r[6] for r in path_rows):.2f} mm; "
              f"sample error median {np.median(pe):.3f} mm, P95 {np.percentile(pe, 95):.3f} mm, max {pe.max():.3f} mm "
              f"over {len(pe)} ok samples.", ""]
    out = HERE / "results" / "engagement.md"
    out.write_text("\n".join(lines) + "\n")
    print(out.read_text())


if __name__ == "__main__":
    main()
