"""Parametric CAD of a cylindrical-cell module: rows of round cells (axes along y, positive caps
on +y) in a plastic holder between two end plates, one nickel strip per row across the caps.

The rows are the module's stack (along +z): the row pitch is the "cell thickness" whose
tolerance walks along the stack. Cells and their strips are rigid parts (they translate with the
stack map at their centre); the holder stretches with it. Support points: one weld spot per cell
on its strip (path ""), and a cut path through each strip between the cells (``cut_strip_rNN``).

Frame: the twin's canonical CAD frame (docs/conventions.md), mm.
"""
from __future__ import annotations

import numpy as np

from ._config import ModuleSpec
from ._geometry import ModuleGeometry, Points, connector_mesh, finish
from ._mesh import MeshBuilder, chamfered_box, cylinder_y

__all__ = ["build_cylindrical"]


def build_cylindrical(spec: ModuleSpec) -> ModuleGeometry:
    """Build the CAD mesh and support points of a ``kind="cylindrical"`` ``spec``.

    Returns
    -------
    ModuleGeometry, with ``part_anchor``, ``part_row``, ``part_col`` and ``column_x`` set.
    """
    s = spec
    W2, H2, Tp, m, p = s.cell_width_mm / 2, s.cell_height_mm / 2, s.end_plate_thickness_mm, \
        s.end_plate_margin_mm, s.cell_thickness_mm
    step, r, ht, pr = s.mesh_step_mm, s.cell_diameter_mm / 2, s.holder_thickness_mm, s.cell_protrusion_mm
    bw, bt = s.busbar_width_mm, s.busbar_thickness_mm
    px = s.cell_width_mm / s.cells_per_row
    z0 = Tp + np.arange(s.n_cells) * p
    cell_z = np.c_[z0, z0 + p]
    zt = float(cell_z[-1, 1])
    zm = cell_z.mean(axis=1)
    xs = -W2 + px * (np.arange(s.cells_per_row) + 0.5)
    breaks = tuple(cell_z.ravel())
    mb, pts = MeshBuilder(), Points()
    anchor, row, col = [], [], []

    def add(name, kind, mesh, a=(np.nan,) * 3, i=-1, j=-1) -> int:
        anchor.append(a)
        row.append(i)
        col.append(j)
        return mb.add(name, kind, mesh)

    add("end_plate_bottom", "end_plate_bottom", chamfered_box((-W2 - m, -H2 - m, 0.0), (W2 + m, H2 + m, Tp), 1.0, step))
    add("end_plate_top", "end_plate_top", chamfered_box((-W2 - m, -H2 - m, zt), (W2 + m, H2 + m, zt + Tp), 1.0, step))
    for name, y0, y1 in (("holder_top", H2 - pr - ht, H2 - pr), ("holder_bottom", -H2 + pr, -H2 + pr + ht)):
        add(name, "holder", chamfered_box((-W2, y0, Tp), (W2, y1, zt), 0.0, step, breaks))
    for i, z in enumerate(zm):
        for j, x in enumerate(xs):
            add(f"cell_r{i:02d}_c{j:02d}", "cell", cylinder_y(x, z, r, -H2, H2), (x, 0.0, z), i, j)
        sid = add(f"strip_r{i:02d}", "busbar",
                  chamfered_box((xs[0] - 0.6 * r, H2, z - bw / 2), (xs[-1] + 0.6 * r, H2 + bt, z + bw / 2),
                                0.0, px / 2, (), tuple(xs)), (0.0, H2, z), i, -1)
        for j, x in enumerate(xs):
            pts.add(f"weld_r{i:02d}_c{j:02d}", (x, H2 + bt, z), (0, 1, 0), "", sid)
        path = f"cut_strip_r{i:02d}"
        for k, x in enumerate(0.5 * (xs[:-1] + xs[1:])):
            pts.add(f"{path}_{k:02d}", (x, H2 + bt, z), (0, 1, 0), path, sid)
    if (conn := connector_mesh(s, zt + Tp)) is not None:
        add("connector", "connector", conn)
    return finish(s, mb, pts, cell_z, part_anchor=np.array(anchor, float), part_row=np.array(row, np.int64),
                  part_col=np.array(col, np.int64), column_x=xs)
