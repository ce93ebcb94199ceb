"""STEP tessellation (batloc.cad): error against the exact surface and time, per chordal tolerance.

Parts made with OCP and written to STEP: a filleted box (3 mm fillets), a 21700-like cylinder
(r 10.5 mm), a large cylinder (r 100 mm) and a module-like assembly (a housing with 2 mm
fillets and 12 cylindrical cells). For each chordal tolerance: triangles, the time of
``read_cad`` (read + mesh + weld, best of 3), and the distance of triangle centroids and edge
midpoints of the curved faces to the exact surface (``surface_deviation``, max and P95). For the
assembly at the default tolerance, also the time of ``build_reference`` on the mesh.

    .venv/bin/python bench/bench_cad.py

Writes bench/results/cad.md.
"""
from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
import _cad_parts as parts  # noqa: E402

from batloc import cad  # noqa: E402
from batloc.reference import ReferenceConfig, build_reference  # noqa: E402

from _env import machine_header, md_table  # noqa: E402

TOLERANCES = (0.2, 0.05, 0.01)


def _parts():
    from OCP.BRepAlgoAPI import BRepAlgoAPI_Cut
    from OCP.BRepPrimAPI import BRepPrimAPI_MakeBox, BRepPrimAPI_MakeCylinder
    from OCP.gp import gp_Ax2, gp_Dir, gp_Pnt

    housing = parts.filleted_box(160.0, 70.0, 85.0, 2.0)
    pocket = BRepPrimAPI_MakeBox(gp_Pnt(3, 3, 3), 154.0, 64.0, 100.0).Shape()
    cells = [BRepPrimAPI_MakeCylinder(gp_Ax2(gp_Pnt(17.0 + 25.0 * i, 20.0 + 30.0 * j, 5.0), gp_Dir(0, 0, 1)),
                                      10.5, 70.0).Shape() for i in range(6) for j in range(2)]
    return {"filleted box 40x30x20, r 3": parts.filleted_box(),
            "cylinder r 10.5, h 70": parts.cylinder(10.5, 70.0),
            "cylinder r 100, h 50": parts.cylinder(100.0, 50.0),
            "module: housing + 12 cells": parts.compound(BRepAlgoAPI_Cut(housing, pocket).Shape(), *cells)}


def main() -> int:
    rows, ref_row = [], None
    with tempfile.TemporaryDirectory() as tmp:
        for name, shape in _parts().items():
            path = Path(tmp) / "part.step"
            parts.write_step(shape, path)
            for tol in TOLERANCES:
                times = []
                for _ in range(3):
                    t0 = time.perf_counter()
                    V, F = cad.read_cad(path, chordal_tolerance_mm=tol)
                    times.append(time.perf_counter() - t0)
                d = cad.surface_deviation(cad.read_shape(path), tol, curved_only=True)
                e = np.concatenate([d["centroids"], d["edge_midpoints"]])
                rows.append([name, tol, len(F), 1000 * min(times), float(np.nanmax(d["vertices"])),
                             float(np.nanmax(e)), float(np.nanpercentile(e, 95)), int(np.isnan(e).sum())])
                print(rows[-1], flush=True)
                if name.startswith("module") and tol == cad.DEFAULT_CHORDAL_TOLERANCE_MM:
                    t0 = time.perf_counter()
                    ref = build_reference((V, F), ReferenceConfig(), cache_dir=None)
                    ref_row = (len(F), len(ref.points), time.perf_counter() - t0)
    out = Path(__file__).parent / "results" / "cad.md"
    text = ("# STEP tessellation: error against the exact surface, and time\n\n" + machine_header() +
            f"- angular tolerance {cad.DEFAULT_ANGULAR_TOLERANCE_DEG} deg throughout; default chordal tolerance "
            f"{cad.DEFAULT_CHORDAL_TOLERANCE_MM} mm\n"
            "- error: distance of triangle centroids and edge midpoints of the curved (non-planar) faces to the "
            "exact B-rep surface (GeomAPI_ProjectPointOnSurf); vertex error: tessellation vertices\n\n" +
            md_table(["part", "chordal tol mm", "triangles", "read_cad ms", "vertex max mm", "max mm",
                      "P95 mm", "unprojected"], rows))
    if ref_row:
        text += (f"\nbuild_reference (default ReferenceConfig) on the module's mesh at the default tolerance: "
                 f"{ref_row[0]} triangles -> {ref_row[1]} points in {ref_row[2]:.2f} s\n")
    out.write_text(text)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
