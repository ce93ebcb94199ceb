"""Stack axis and lattice found from the CAD of many twin designs, each in a random frame.

For the campaign's five module types and ``--per-kind`` pouch, prismatic and cylindrical designs
drawn by ``ModuleSpec.draw``: the angle of the stack axis found to the twin's (its z), whether a
lattice was declared, the angle of its second direction to the twin's columns (x), the repetition
scores and the round share that declares a lattice (docs/conventions.md, "The stack axis").

    .venv/bin/python bench/stack_axis_survey.py            # writes bench/results/stack_axis_survey.md
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _env import machine_header, md_table  # noqa: E402


def _deg(a, b) -> float:
    return float(np.degrees(np.arccos(min(1.0, abs(float(np.dot(a, b)))))))


def main() -> None:
    from scipy.spatial.transform import Rotation

    import batloc.campaign as C
    from batloc.placement import _round_share, find_stack_axes, mesh_surface_elements, resting_candidates
    from batloc.sim import ModuleSpec
    from batloc.sim._modules import build_module

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-kind", type=int, default=6)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "stack_axis_survey.md"))
    args = ap.parse_args()
    designs = [(C.MODULE_TYPES[k][0], C._module_spec(k)) for k in range(len(C.MODULE_TYPES))]
    rng = np.random.default_rng(args.seed)
    for kind in ("pouch", "prismatic", "cylindrical"):
        designs += [(f"{kind}_drawn{r}", ModuleSpec.draw(rng, kind)) for r in range(args.per_kind)]
    rows, worst = [], {"stack": 0.0, "lattice": 0.0}
    for n, (name, spec) in enumerate(designs):
        g = build_module(spec)
        R = Rotation.random(random_state=n).as_matrix()
        V = g.vertices @ R.T + [10.0, 20.0, 30.0]
        C_, N, A = mesh_surface_elements(V, g.triangles)
        found = find_stack_axes(C_, N, np.array([c.up for c in resting_candidates(V)]), weights=A, spacing_mm=0.5)
        z, x, y = R @ [0.0, 0.0, 1.0], R @ [1.0, 0.0, 0.0], R @ [0.0, 1.0, 0.0]
        share = _round_share(N, A, z, y)  # round about the twin's cell axis (y), across its stack (z)
        e_axis = _deg(found.axis, z)
        e_lat = None if found.lattice_axis is None else _deg(found.lattice_axis, x)
        worst["stack"] = max(worst["stack"], e_axis)
        if e_lat is not None:
            worst["lattice"] = max(worst["lattice"], e_lat)
        rows.append([name, spec.kind, spec.n_cells, round(e_axis, 3), round(found.score, 3),
                     "yes" if found.lattice_axis is not None else "no", "" if e_lat is None else round(e_lat, 3),
                     "" if e_lat is None else round(found.lattice_score, 3), round(share, 3)])
        print(name, rows[-1][3:], flush=True)
    cyl = [r for r in rows if r[1] == "cylindrical"]
    stacks = [r for r in rows if r[1] != "cylindrical"]
    text = (f"# Stack axis and lattice found from the CAD\n{machine_header()}\n"
            f"- {len(rows)} designs, each in a random frame (rotation seeded by its row); reproduce: "
            f"`.venv/bin/python bench/stack_axis_survey.py --per-kind {args.per_kind} --seed {args.seed}`\n"
            f"- stacks with a lattice declared: {sum(r[5] == 'yes' for r in stacks)} of {len(stacks)}; "
            f"holders with one: {sum(r[5] == 'yes' for r in cyl)} of {len(cyl)}\n"
            f"- worst stack-axis angle {worst['stack']:.3f} deg, worst lattice-direction angle {worst['lattice']:.3f} deg\n"
            f"- round share (area round about the cell axis y, across the stack z): stacks "
            f"{min(r[8] for r in stacks):.3f}-{max(r[8] for r in stacks):.3f}, holders "
            f"{min(r[8] for r in cyl):.3f}-{max(r[8] for r in cyl):.3f} (a lattice from 0.08)\n\n"
            + md_table(["design", "kind", "cells (rows)", "axis error deg", "score", "lattice", "lattice error deg",
                        "lattice score", "round share"], rows) + "\n")
    Path(args.out).write_text(text)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
