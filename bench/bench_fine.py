"""The fine stage on simulated 12-cell pouch modules: support-point error against truth.

Each case: ``batloc.sim.simulate_case`` (seeded; some with strong swelling, stack growth up to
~18 mm), the reference cloud from the CAD (``batloc.reference.build_reference``), the scan from the
views through the pipeline's own acquisition (``batloc.pipeline.acquire``), and the rigid pose from
the coarse stage (``coarse_register``; ``--pose true`` uses the true pose with a 0.5 deg / 1 mm
perturbation instead). Then ``fine_register`` with

- the presets' fine settings (A fast, B default, C accurate; ``PRESET_FINE`` below),
- the original program's settings from issue 5 (``-g10 -b2 -l50 -w0.1``, 4000 points, default
  normalisation, similarity transform, no normals) run by our implementation,
- a sweep of the number of downsampled points (the paper's Fig. 6: runtime vs error), one curve
  per kernel (gauss, imq, rq) and convergence setting, plus the original's settings.

This is BCPD++ alone: the pipeline's along-stack step that follows it (bench_pipeline.py) is not
in these numbers.

Errors are |deformed support point - true camera position| over all support points of a case (mm);
we quote the median and P95 of each case and their mean over cases. Runtimes: wall time of the whole
fine stage (downsampling, normals, BCPD++, interpolation, quality measures), median over cases.

    .venv/bin/python bench/bench_fine.py [--seeds 0 1 2 3 4 5] [--pose coarse|true]

Writes bench/results/bcpd_fine.md and bench/results/bcpd_fig6.png. Cases are cached in
``$BATLOC_BENCH_CACHE`` (default: a folder under the system temp dir).
"""
from __future__ import annotations

import argparse
import os
import pickle
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from batloc.registration.bcpd import BCPDConfig  # noqa: E402
from batloc.registration.fine import FineConfig, fine_register  # noqa: E402
from batloc.transforms import apply, make_transform  # noqa: E402

from _env import machine_header, md_table  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("BATLOC_BENCH_CACHE", Path(tempfile.gettempdir()) / "batloc-bench-cache"))
SWOLLEN = {1, 4, 7, 11}  # seeds simulated with swelling_bias 0.8 (large stack growth)

def _preset_fine() -> dict:
    from batloc.config import PRESETS

    return {k: v.fine for k, v in PRESETS.items()}


#: The presets' fine-stage settings, as shipped (batloc.config.PRESETS).
PRESET_FINE = _preset_fine()

#: Fig. 6's curves: preset B's settings with one thing changed (kernel or convergence).
CURVES = {
    "gauss (preset B)": {},
    "imq kernel": {"kernel": "imq"},
    "rq kernel": {"kernel": "rq"},
    "loose convergence (tol 1e-4, min 10 loops)": {"tol": 1e-4, "min_iter": 10},
}

#: The original program's settings from issue 5, run by our implementation.
ORIGINAL = FineConfig(n_points=4000, use_normals=False, bcpd=BCPDConfig(
    omega=0.1, lmbd=50.0, beta=2.0, gamma=10.0, tol=1e-4, nystrom_g=150, nystrom_p=300, kdtree=True,
    kdtree_sigma=0.3))


def _rotvec(v):
    th = np.linalg.norm(v)
    k = v / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def load_case(seed: int, kind: str = "pouch") -> dict:
    """Simulated case (arrays only), with reference cloud, acquired scan and both poses."""
    CACHE.mkdir(parents=True, exist_ok=True)
    f = CACHE / (f"fine_case_{seed}.pkl" if kind == "pouch" else f"fine_case_{kind}_{seed}.pkl")
    if f.exists():
        with open(f, "rb") as fh:
            return pickle.load(fh)
    from batloc.config import get_preset
    from batloc.pipeline import acquire
    from batloc.reference import build_reference
    from batloc.registration.coarse import coarse_register
    from batloc.sim import SimConfig, simulate_case

    pcfg = get_preset("B")
    simkw = {"swelling_bias": 0.8} if seed in SWOLLEN else {}
    case = simulate_case(seed, config=SimConfig(calibration_captures=False, **simkw), kind=kind,
                         n_cells=12 if kind == "pouch" else None)
    ref = build_reference(case.reference_mesh, pcfg.reference, cache_dir=CACHE / "reference")
    cloud, _, _ = acquire(None, case.views, case.calibration, pcfg)
    t0 = time.perf_counter()
    coarse = coarse_register(ref, cloud, pcfg.coarse, up_camera=case.calibration.object_to_camera[:3, 2])
    d = dict(seed=seed, growth=float(case.params["stack_length_change_mm"]), ref=ref.points,
             refn=ref.normals, scan=cloud.points, scann=cloud.normals, sp=case.points.xyz,
             truth=case.truth.camera, T_true=case.reference_to_camera,
             T_coarse=np.asarray(coarse.reference_to_camera), coarse_valid=bool(coarse.valid),
             coarse_s=time.perf_counter() - t0)
    with open(f, "wb") as fh:
        pickle.dump(d, fh)
    return d


def pose_of(d: dict, mode: str) -> np.ndarray:
    if mode == "coarse":
        return d["T_coarse"]
    rng = np.random.default_rng(d["seed"])
    a = rng.normal(size=3)
    t = rng.normal(size=3)
    P = make_transform(_rotvec(a / np.linalg.norm(a) * np.deg2rad(0.5)), t / np.linalg.norm(t) * 1.0)
    return P @ d["T_true"]


def run(d: dict, cfg: FineConfig, T: np.ndarray) -> dict:
    ref_cam, sp, refn = apply(T, d["ref"]), apply(T, d["sp"]), d["refn"] @ T[:3, :3].T
    t0 = time.perf_counter()
    r = fine_register(ref_cam, d["scan"], sp, cfg, reference_normals=refn, scan_normals=d["scann"]).fine
    wall = time.perf_counter() - t0
    e = np.linalg.norm(r.query_deformed - d["truth"], axis=1)
    return dict(med=float(np.median(e)), p95=float(np.percentile(e, 95)), max=float(e.max()), time=wall,
                n_iter=r.n_iter, resid=r.residual_mm, sigma=float(np.median(r.query_sigma_mm)),
                within95=float(np.mean(e <= 2.796 * r.query_sigma_mm)))


def summarise(name: str, runs: list[dict]) -> list:
    meds = [r["med"] for r in runs]
    p95 = [r["p95"] for r in runs]
    return [name, float(np.mean(meds)), float(np.max(meds)), float(np.mean(p95)), float(np.max(p95)),
            float(np.median([r["time"] for r in runs])), float(np.max([r["time"] for r in runs])),
            float(np.median([r["n_iter"] for r in runs])), float(np.median([r["resid"] for r in runs])),
            float(np.median([r["sigma"] for r in runs])), float(np.mean([r.get("within95", np.nan) for r in runs]))]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    ap.add_argument("--pose", choices=["coarse", "true"], default="coarse")
    ap.add_argument("--kind", choices=["pouch", "prismatic"], default="pouch",
                    help="module kind (pouch: 12 cells; prismatic: cell count drawn from the seed)")
    ap.add_argument("--sweep", type=int, nargs="+", default=[1000, 2000, 3500, 5000, 6500, 10000, 14000])
    ap.add_argument("--out", default=str(REPO / "bench" / "results" / "bcpd_fine.md"))
    a = ap.parse_args(argv)
    header = machine_header()
    cases = [load_case(s, a.kind) for s in a.seeds]
    poses = [pose_of(d, a.pose) for d in cases]
    case_rows = []
    for d, T in zip(cases, poses):
        rigid = np.linalg.norm(apply(T, d["sp"]) - d["truth"], axis=1)
        dT = np.linalg.inv(d["T_true"]) @ T
        ang = np.degrees(np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1)))
        case_rows.append([d["seed"], d["growth"], len(d["ref"]), len(d["scan"]), len(d["sp"]), ang,
                          float(np.linalg.norm(dT[:3, 3])), float(np.median(rigid)),
                          float(np.percentile(rigid, 95))])
    methods = {"rigid pose only": None, "original's settings (issue 5), 4000 pts": ORIGINAL}
    methods.update({f"preset {k}: n_points={v.n_points}": v for k, v in PRESET_FINE.items()})
    rows, per_case = [], {}
    for name, cfg in methods.items():
        if cfg is None:
            runs = []
            for d, T in zip(cases, poses):
                e = np.linalg.norm(apply(T, d["sp"]) - d["truth"], axis=1)
                runs.append(dict(med=float(np.median(e)), p95=float(np.percentile(e, 95)), max=float(e.max()),
                                 time=0.0, n_iter=0, resid=float("nan"), sigma=float("nan")))
        else:
            runs = [run(d, cfg, T) for d, T in zip(cases, poses)]
        per_case[name] = runs
        rows.append(summarise(name, runs))
        print(rows[-1], file=sys.stderr, flush=True)
    base = PRESET_FINE["B"]
    curves = {}
    for label, upd in CURVES.items():
        cfg_c = base.model_copy(update={"bcpd": base.bcpd.model_copy(update=upd)})
        curves[label] = []
        for n in a.sweep:
            runs = [run(d, cfg_c.model_copy(update={"n_points": n}), T) for d, T in zip(cases, poses)]
            curves[label].append(summarise(f"{n}", runs))
            print(label, curves[label][-1], file=sys.stderr, flush=True)
    sweep_rows = curves["gauss (preset B)"]
    orig_sweep = []
    for n in a.sweep:
        runs = [run(d, ORIGINAL.model_copy(update={"n_points": n}), T) for d, T in zip(cases, poses)]
        orig_sweep.append(summarise(f"{n}", runs))
        print("orig", orig_sweep[-1], file=sys.stderr, flush=True)

    png = "bcpd_fig6.png" if a.kind == "pouch" else f"bcpd_fig6_{a.kind}.png"
    _plot(curves, orig_sweep, Path(a.out).with_name(png))
    cols = ["method", "median err mm (mean over cases)", "median err (worst case)", "P95 err mm (mean)",
            "P95 (worst case)", "fine stage s (median)", "s (max)", "loops", "residual mm", "sigma mm (median)",
            "errors within 2.8 sigma"]
    pc_cols = ["method"] + [f"seed {d['seed']} med/P95" for d in cases]
    pc_rows = [[name] + [f"{r['med']:.2f}/{r['p95']:.2f}" for r in runs] for name, runs in per_case.items()]
    la = os.getloadavg()
    preset_lines = "".join(f"- preset {k}: `{v!r}`\n" for k, v in PRESET_FINE.items())
    text = (
        f"# Fine stage (BCPD++) on simulated {a.kind} modules: support-point error against truth\n\n" + header +
        f"- load average at end: {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f}\n"
        f"- command: `.venv/bin/python bench/bench_fine.py --seeds {' '.join(map(str, a.seeds))} --pose {a.pose} "
        f"--kind {a.kind} --sweep {' '.join(map(str, a.sweep))}"
        f"{' --out ' + a.out if a.out != ap.get_default('out') else ''}`\n"
        f"- pose: {'the coarse stage (FPFH + TEASER++ + ICP)' if a.pose == 'coarse' else 'true pose with a 0.5 deg / 1 mm perturbation'}\n\n"
        "## Cases\n\n" + md_table(["seed", "stack growth mm", "reference pts", "scan pts", "support pts",
                                   "pose err deg", "pose err mm", "rigid median err mm", "rigid P95 mm"], case_rows) +
        "\n## Methods\n\n" + md_table(cols, rows) + "\n" + md_table(pc_cols, pc_rows) +
        "\n`sigma mm` is the posterior std per coordinate of the support points (`query_sigma_mm`); "
        "`errors within 2.8 sigma` is the fraction of support points whose 3D error is inside the radius "
        "that would hold 95 % of them if the posterior were right (isotropic Gaussian). It is far below "
        "0.95: the posterior only sees the noise of the matching, not the sliding along faces that "
        "dominates the error, so it is an optimistic, relative error bar.\n"
        "\nThe original program itself is not available here; its numbers from issue 5 on a 14 mm case with the "
        "true pose were median 1.43 mm, P95 2.35 mm in about 100 s on 2 cores.\n\n"
        "## Settings\n\n" + preset_lines + f"- original's settings: `{ORIGINAL!r}`\n\n"
        "## Fig. 6: runtime vs error as the number of downsampled points varies (preset B's other settings)\n\n" +
        md_table(["n_points"] + cols[1:], sweep_rows) +
        "".join(f"\nSame sweep, {label}:\n\n" + md_table(["n_points"] + cols[1:], rows_c)
                for label, rows_c in curves.items() if rows_c is not sweep_rows) +
        "\nSame sweep with the original's settings:\n\n" + md_table(["n_points"] + cols[1:], orig_sweep) +
        f"\n![Fig. 6]({png})\n")
    Path(a.out).write_text(text)
    print(text)


def _plot(curves: dict, orig, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    series = [(rows, label, "o-", f"C{i}") for i, (label, rows) in enumerate(curves.items())]
    series.append((orig, "original's settings", "s--", "C7"))
    for rows, label, m, col in series:
        t = [r[5] for r in rows]
        ax[0].plot(t, [r[1] for r in rows], m, color=col, label=f"{label}: median")
        ax[0].plot(t, [r[3] for r in rows], m, color=col, alpha=0.35, label=f"{label}: P95")
        if col == "C0":
            for r in rows:
                ax[0].annotate(r[0], (r[5], r[1]), fontsize=7)
        ax[1].plot([int(r[0]) for r in rows], t, m, color=col, label=label)
    ax[0].set_yscale("log")
    ax[0].set_xlabel("fine stage runtime, s (median over cases)")
    ax[0].set_ylabel("support-point error, mm (mean over cases)")
    ax[0].axhline(1.0, color="gray", lw=0.5)
    ax[0].legend(fontsize=7)
    ax[1].set_xlabel("downsampled points (each set)")
    ax[1].set_ylabel("runtime, s")
    ax[1].legend(fontsize=7)
    fig.suptitle("BCPD++ on simulated modules: runtime vs support-point error (cf. Hirose, Fig. 6)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


if __name__ == "__main__":
    main()
