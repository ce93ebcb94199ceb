"""Calibration accuracy and speed on the digital twin's calibration captures.

    .venv/bin/python bench/bench_calibration.py [--seeds 5] [--out bench/results/calibration.md]

Per seed: a twin case (``batloc.sim.simulate_case`` with its default calibration scenes:
8 turntable angles, 14 robot poses, calibration stride 3; the module views at stride 16 since
they are not used here). For each corner lift (``plane``: ray cut with a local plane, the
default; ``bilinear``: bilinear interpolation of the xyz) it measures the turntable axis and
``object_to_camera`` errors and the eye-to-hand errors of every closed-form method and of the
refinement, against the twin's truth, and the time of each stage. Two robustness studies on
the same detections: fewer turntable angles, and noise added to the robot's flange poses.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batloc.calibration import (  # noqa: E402
    HAND_EYE_METHODS,
    BoardConfig,
    HandEyeConfig,
    TurntableConfig,
    detect_board,
    fit_hand_eye,
    fit_turntable,
)
from batloc.calibration._se3 import rotvec_to_matrix  # noqa: E402
from batloc.errors import InputError  # noqa: E402
from batloc.transforms import make_transform, rotation_error_deg, translation_error  # noqa: E402

from _env import machine_header, md_table  # noqa: E402


def axis_err(a, O2C) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ O2C[:3, 2], -1, 1))))


def point_err(X, C2R, dets) -> float:
    """Distance (mm) between the estimated and true robot-frame positions of the centre of the
    captured working volume (the mean board origin in the camera frame)."""
    p = np.mean([d.board_to_camera[:3, 3] for d in dets], axis=0)
    return float(np.linalg.norm(X[:3, :3] @ p + X[:3, 3] - C2R[:3, :3] @ p - C2R[:3, 3]))


def med(xs) -> float:
    return float(statistics.median(xs))


def detect(scene, cfg: BoardConfig):
    """Detections, their times (s) and the indices of the captures where the board was found
    (the twin sometimes lets the board leave the image: those captures are skipped, counted)."""
    dets, times, used, t_missing = [], [], [], 0.0
    for k, (xyz, rgb) in enumerate(scene.captures):
        t = time.perf_counter()
        try:
            dets.append(detect_board(xyz, rgb, scene.board, config=cfg))
        except InputError:
            t_missing += time.perf_counter() - t
            continue
        times.append(time.perf_counter() - t)
        used.append(k)
    return dets, times, used, t_missing


def noisy_poses(poses, rng, sigma_mm, sigma_deg):
    out = []
    for F in poses:
        dR = rotvec_to_matrix(rng.normal(0, np.deg2rad(sigma_deg), 3))
        out.append(F @ make_transform(dR, rng.normal(0, sigma_mm, 3)))
    return out


#: Robot flange pose errors (σ per axis: mm, degrees) of the noise study.
NOISE_LEVELS = ((0.05, 0.005), (0.1, 0.01), (0.2, 0.02), (0.5, 0.05))


def plot_noise(rows_noise, path: Path) -> None:
    """PNG: median camera_to_robot error vs robot pose noise, closed forms and refinements."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = sorted({r[1] for r in rows_noise})
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, style in (("park", "o--"), ("tsai", "s--"), ("daniilidis", "^--"), ("refined", "o-"),
                        ("refined (corners)", "x-")):
        for j, ax in enumerate(axes):
            med_err = [np.median([r[3][name][j] for r in rows_noise if r[1] == lv]) for lv in levels]
            ax.plot(levels, med_err, style, label=name)
    axes[0].set_ylabel("rotation error (°)")
    axes[1].set_ylabel("translation error (mm)")
    for ax in axes:
        ax.set_xlabel("flange pose noise σ (mm per axis; degrees = mm / 10)")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle("Eye-to-hand camera_to_robot error vs robot pose errors (median over twin seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "calibration.md")
    args = ap.parse_args(argv)
    header = machine_header()
    from batloc.sim import SimConfig, simulate_case

    lifts = ("plane", "bilinear")
    rows_tt, rows_he, rows_time = {l: [] for l in lifts}, {l: [] for l in lifts}, {l: [] for l in lifts}
    rows_n, rows_noise = [], []
    sim_times = []
    for seed in range(args.seeds):
        t = time.perf_counter()
        case = simulate_case(seed=seed, config=SimConfig(stride=16))
        sim_times.append(time.perf_counter() - t)
        tts, hes = case.turntable_captures, case.handeye_captures
        O2C, C2R = tts.object_to_camera, hes.camera_to_robot
        for lift in lifts:
            bcfg = BoardConfig(lift=lift)
            d_tt, t_dtt, u_tt, miss_tt = detect(tts, bcfg)
            d_he, t_dhe, u_he, miss_he = detect(hes, bcfg)
            angles = [tts.angles_deg[i] for i in u_tt]
            poses = [hes.flange_to_robot[i] for i in u_he]
            t = time.perf_counter()
            tt = fit_turntable(d_tt, angles, tts.board, config=TurntableConfig(board=bcfg))
            t_tt = time.perf_counter() - t
            t = time.perf_counter()
            he = fit_hand_eye(d_he, poses, hes.board, config=HandEyeConfig(board=bcfg))
            t_he = time.perf_counter() - t
            rows_tt[lift].append([seed, f"{len(d_tt)} of {len(tts.captures)}", axis_err(tt.axis_camera, O2C),
                                  rotation_error_deg(tt.object_to_camera, O2C),
                                  translation_error(tt.object_to_camera, O2C), tt.residual_mm, tt.axis_std_deg])
            errs = {m: (rotation_error_deg(X, C2R), translation_error(X, C2R)) for m, (X, _) in he.per_method.items()}
            errs["refined"] = (rotation_error_deg(he.camera_to_robot, C2R), translation_error(he.camera_to_robot, C2R))
            hc = fit_hand_eye(d_he, poses, hes.board, config=HandEyeConfig(board=bcfg, refine_on="corners"))
            errs["refined (corners)"] = (rotation_error_deg(hc.camera_to_robot, C2R),
                                         translation_error(hc.camera_to_robot, C2R))
            rows_he[lift].append((seed, errs, he.rms_mm, float(he.residual_rot_deg.max()), he.method,
                                  point_err(he.camera_to_robot, C2R, d_he), he.point_std_mm))
            rows_time[lift].append([med(t_dtt), med(t_dhe), t_tt, t_he,
                                    sum(t_dtt) / len(t_dtt) * 8 + t_tt, sum(t_dhe) / len(t_dhe) * 14 + t_he,
                                    (miss_tt + miss_he) / max(1, len(tts.captures) + len(hes.captures)
                                                              - len(u_tt) - len(u_he))])
            if lift == "plane":
                if len(d_tt) == len(tts.captures):  # subsets of a complete turn only
                    for n in (3, 4, 8):
                        idx = np.linspace(0, len(d_tt), n, endpoint=False).astype(int)
                        r = fit_turntable([d_tt[i] for i in idx], [angles[i] for i in idx], tts.board)
                        rows_n.append([seed, len(idx), axis_err(r.axis_camera, O2C),
                                       translation_error(r.object_to_camera, O2C)])
                rng = np.random.default_rng(seed)
                for smm, sdeg in NOISE_LEVELS:
                    noisy = noisy_poses(poses, rng, smm, sdeg)
                    r = fit_hand_eye(d_he, noisy, hes.board)
                    rc = fit_hand_eye(d_he, noisy, hes.board, config=HandEyeConfig(refine_on="corners"))
                    e = {m: (rotation_error_deg(X, C2R), translation_error(X, C2R)) for m, (X, _) in r.per_method.items()}
                    e["refined"] = (rotation_error_deg(r.camera_to_robot, C2R), translation_error(r.camera_to_robot, C2R))
                    e["refined (corners)"] = (rotation_error_deg(rc.camera_to_robot, C2R),
                                              translation_error(rc.camera_to_robot, C2R))
                    rows_noise.append((seed, smm, sdeg, e, r.rms_mm, point_err(r.camera_to_robot, C2R, d_he),
                                       r.point_std_mm))
        print(f"seed {seed} done", file=sys.stderr)

    md = ["# Calibration: turntable axis and eye-to-hand on the digital twin\n", header,
          f"- reproduce: `.venv/bin/python bench/bench_calibration.py --seeds {args.seeds}`\n",
          f"- cases: `simulate_case(seed, SimConfig(stride=16))`, seeds 0..{args.seeds - 1}: default calibration "
          "scenes (8 turntable angles, 14 robot poses, calibration stride 3, depth noise ~0.1 mm along the ray); "
          f"twin generation {med(sim_times):.1f} s median per case (not part of the calibration times)\n",
          "- errors are against the twin's truth: axis = angle between axis directions; rotation = geodesic "
          "angle of R_true^T R_est; translation = |t_est - t_true| (mm)\n",
          "- targets (issue 3): axis < 0.05°, eye-to-hand rotation < 0.1°, translation < 0.5 mm\n"]
    for lift in lifts:
        R = np.array([r[2:] for r in rows_tt[lift]])
        md.append(f"\n## Turntable, lift = `{lift}`\n")
        md.append(md_table(["seed", "captures", "axis err (°)", "object_to_camera rot err (°)",
                            "object_to_camera trans err (mm)", "fit RMS (mm)", "axis std from fit (°)"],
                           rows_tt[lift] + [["median", "", *np.median(R, axis=0).tolist()],
                                            ["max", "", *R.max(axis=0).tolist()]]))
        md.append(f"\n## Eye-to-hand, lift = `{lift}` (rotation err ° / translation err mm)\n")
        names = list(HAND_EYE_METHODS) + ["refined", "refined (corners)"]
        table = []
        for seed, errs, rms, rotmax, best, perr, pstd in rows_he[lift]:
            table.append([seed] + [f"{errs[m][0]:.4f} / {errs[m][1]:.3f}" for m in names]
                         + [rms, rotmax, best, perr, pstd])
        mx = [max(r[1][m][0] for r in rows_he[lift]) for m in names]
        mt = [max(r[1][m][1] for r in rows_he[lift]) for m in names]
        table.append(["max"] + [f"{a:.4f} / {b:.3f}" for a, b in zip(mx, mt)] + ["", "", "", "", ""])
        md.append("`refined` = the default refinement (per-pose rotation/translation discrepancies, each "
                  "weighted by its RMS); `refined (corners)` = 3D corner residuals. Corner RMS, pose "
                  "residual, point err (true error at the working volume's centre, robot frame) and point std "
                  "(`HandEyeCalibration.point_std_mm`, from the fit's covariance) are the default's.\n\n")
        md.append(md_table(["seed"] + names + ["corner RMS (mm)", "max pose rot residual (°)", "seed method",
                                               "point err (mm)", "point std (mm)"], table))
    md.append("\n## Time per stage (median over seeds, s)\n")
    trow = []
    for lift in lifts:
        A = np.array(rows_time[lift])
        T = np.median(A, axis=0)
        T[-1] = A[:, -1].max()
        trow.append([lift, *T.tolist()])
    md.append(md_table(["lift", "detect+lift+pose per turntable capture", "per hand-eye capture",
                        "turntable joint fit", "hand-eye (5 closed forms + refinement)",
                        "turntable total (8 captures)", "hand-eye total (14 captures)",
                        "per capture without the board (max)"], trow))
    md.append("\nTotals: mean detection time × 8 (or 14) + the fit. A capture where the board is not found "
              "costs more (OpenCV's full search after its fast check fails; 0 where none failed). "
              "The CLI adds reading the .npz captures and Python start-up.\n")
    md.append("\n## Turntable with fewer angles (lift = plane; evenly spread subsets of the seeds whose 8 "
              "captures all show the board)\n")
    N = np.array(rows_n, dtype=float)
    nrows = [[int(n), float(np.median(N[N[:, 1] == n, 2])), float(N[N[:, 1] == n, 2].max()),
              float(np.median(N[N[:, 1] == n, 3]))] for n in sorted(set(N[:, 1]))]
    md.append(md_table(["captures", "axis err median (°)", "axis err max (°)", "trans err median (mm)"], nrows))
    md.append("\n## Eye-to-hand with noisy robot poses (lift = plane; max over seeds of rot err ° / trans err mm; "
              "one noise draw per seed and level)\n")
    nt = []
    for smm, sdeg in sorted({(r[1], r[2]) for r in rows_noise}):
        sel = [r for r in rows_noise if r[1] == smm and r[2] == sdeg]
        names = list(HAND_EYE_METHODS) + ["refined", "refined (corners)"]
        nt.append([f"{smm} mm, {sdeg}°"] + [f"{max(r[3][m][0] for r in sel):.4f} / {max(r[3][m][1] for r in sel):.3f}"
                                              for m in names] + [max(r[4] for r in sel)]
                  + [float(np.sqrt(np.mean([r[5] ** 2 for r in sel]))), float(np.mean([r[6] for r in sel]))])
    md.append(md_table(["flange pose noise (σ per axis)"] + list(HAND_EYE_METHODS)
                       + ["refined", "refined (corners)", "corner RMS (mm)", "point err RMS (mm)",
                          "point std mean (mm)"], nt))
    md.append("\nThe flange poses get a random rigid error per pose (σ per axis as given), as a real robot's "
              "absolute accuracy would. The corner refinement treats the poses as exact and lets their "
              "errors leak into the camera pose; the default pose-weighted refinement does not.\n")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    png = args.out.with_name(args.out.stem + "_robot_noise.png")
    plot_noise(rows_noise, png)
    md.append(f"\n![camera_to_robot error vs robot pose noise]({png.name})\n")
    args.out.write_text("".join(md))
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
