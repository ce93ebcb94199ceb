"""Warm start on twin designs: the speculation on all views but the last, then the warm finish with
warm_start.stack_iterations A against B; errors against truth (ok points) and time (issue 14).

    .venv/bin/python bench/bench_warm_designs.py 8 3 > bench/results/warm_designs.md
"""
import sys
import time

import numpy as np

from batloc.acquisition import Merger
from batloc.config import get_preset, with_reference_up
from batloc.pipeline import localize
from batloc.reference import build_reference
from batloc.sim import small_case

designs = [
    dict(seed=41, kind="pouch", stride=6),
    dict(seed=42, kind="prismatic", stride=6),
    dict(seed=43, kind="cylindrical", stride=6),
    dict(seed=44, kind="pouch", stride=6, fixture="jaws", export_frame="random"),
    dict(seed=45, kind="prismatic", stride=6, fixture="base_block", export_frame="random"),
    dict(seed=46, kind="pouch", stride=6, orientation="horizontal", fixture="base_block"),
    dict(seed=47, kind="cylindrical", stride=6, fixture="jaws", export_frame="random"),
    dict(seed=48, kind="prismatic", stride=6, orientation="horizontal"),
]


def truth_err(res, case):
    d = res.to_dict()
    P = np.array([p.get("robot", [np.nan] * 3) for p in d["points"]], float)
    ok = np.array([p["status"] == "ok" for p in d["points"]])
    e = np.linalg.norm(P - np.asarray(case.truth.robot, float), axis=1)
    return ok, e

def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    A, B = (int(argv[0]), int(argv[1])) if len(argv) >= 2 else (8, 3)
    print(f'# warm along-stack rounds {A} against {B} (twin designs, preset B, up given, stride 6)')
    for dsg in designs:
        seed = dsg.pop("seed")
        case = small_case(seed, **dsg)
        up = np.asarray(case.reference_to_object)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        cfg0 = with_reference_up(get_preset("B"), up)
        ref = build_reference(case.reference_mesh, cfg0.reference)
        kw = dict(calibration=case.calibration, fixture=case.fixture_mesh)
        m = Merger(case.calibration.object_to_camera, config=cfg0.preprocess)
        for a, c in case.views[:-1]:
            m.add_view(c, a)
        out = []
        for it in (A, B):
            cfg = cfg0.model_copy(update={"warm_start": cfg0.warm_start.model_copy(update={"stack_iterations": it})})
            spec = localize(ref, case.points, merged=m.so_far(), config=cfg, **kw)
            m2 = Merger(case.calibration.object_to_camera, config=cfg.preprocess)
            for a, c in case.views:
                m2.add_view(c, a)
            mg = m2.finish()
            t0 = time.perf_counter()
            res = localize(ref, case.points, merged=mg, config=cfg, warm_start=spec, **kw)
            t = time.perf_counter() - t0
            ok, e = truth_err(res, case)
            ws = res.quality.get("warm_start") or {}
            st = res.extras["deformation_fit"].stack if res.extras["deformation_fit"] else None
            out.append(f"iters {it}: {res.status:8s} {t:.2f} s kept {ws.get('kept')} stack loops {st.n_iter if st else '-'} "
                       f"ok {ok.sum()}/{len(ok)} med {np.median(e[ok]) if ok.any() else np.nan:.3f} max {e[ok].max() if ok.any() else np.nan:.3f}")
        print("-", seed, dsg, "spec", spec.status, "|", " | ".join(out), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
