"""Parametric battery-module CAD: a stack of pouch or prismatic cells between end plates, held by
straps (pouch) or side housing plates (prismatic), with terminals/tabs and series busbars on the
+y side, and the support points a disassembly planner would choose on it (cylindrical cells in a
holder: :mod:`._cylindrical`).

Frame: the twin's canonical CAD frame (docs/conventions.md), mm.
"""
from __future__ import annotations

import numpy as np

from ._config import ModuleSpec
from ._cylindrical import build_cylindrical
from ._geometry import ModuleGeometry, Points, connector_mesh, finish
from ._mesh import MeshBuilder, chamfered_box

__all__ = ["ModuleGeometry", "build_module"]


def build_module(spec: ModuleSpec) -> ModuleGeometry:
    """Build the CAD mesh (per-triangle part labels) and support points of ``spec``.

    Parameters
    ----------
    spec : ModuleSpec

    Returns
    -------
    ModuleGeometry
    """
    if spec.kind == "cylindrical":
        return build_cylindrical(spec)
    s = spec
    W2, H2, t, Tp, m = s.cell_width_mm / 2, s.cell_height_mm / 2, s.cell_thickness_mm, \
        s.end_plate_thickness_mm, s.end_plate_margin_mm
    step = s.mesh_step_mm
    zb = Tp
    z0 = zb + np.arange(s.n_cells) * (t + s.cell_gap_mm)
    cell_z = np.c_[z0, z0 + t]
    zt = float(cell_z[-1, 1])
    zm = cell_z.mean(axis=1)
    breaks = tuple(cell_z.ravel())
    mb, pts = MeshBuilder(), Points()

    mb.add("end_plate_bottom", "end_plate_bottom",
           chamfered_box((-W2 - m, -H2 - m, 0.0), (W2 + m, H2 + m, zb), 1.0, step))
    top = mb.add("end_plate_top", "end_plate_top",
                 chamfered_box((-W2 - m, -H2 - m, zt), (W2 + m, H2 + m, zt + Tp), 1.0, step))
    for i, (a, b) in enumerate(cell_z):
        mb.add(f"cell_{i:02d}", "cell", chamfered_box((-W2, -H2, a), (W2, H2, b), s.cell_chamfer_mm, step))

    # terminals / tabs on +y, busbars in series: busbar k joins cells k and k+1 at x = +a (k even) or -a
    a = s.terminal_offset_mm
    tl, tw, tt = s.terminal_length_mm, s.terminal_width_mm, s.terminal_thickness_mm
    bw, bt = s.busbar_width_mm, s.busbar_thickness_mm
    ext = tt / 2 + 3.0
    y_front = H2 + tl + bt
    for i in range(s.n_cells):
        for sx, tag in ((+1, "a"), (-1, "b")):
            mb.add(f"terminal_{i:02d}{tag}", "terminal",
                   chamfered_box((sx * a - tw / 2, H2, zm[i] - tt / 2), (sx * a + tw / 2, H2 + tl, zm[i] + tt / 2),
                                 0.0, step))
    for k in range(s.n_cells - 1):
        xb = a if k % 2 == 0 else -a
        pid = mb.add(f"busbar_{k:02d}", "busbar",
                     chamfered_box((xb - bw / 2, H2 + tl, zm[k] - ext), (xb + bw / 2, y_front, zm[k + 1] + ext),
                                   0.0, step / 2, breaks))
        for c in (k, k + 1):
            for dx, tag in ((-bw / 4, "a"), (bw / 4, "b")):
                pts.add(f"weld_bb{k:02d}_c{c:02d}{tag}", (xb + dx, y_front, zm[c]), (0, 1, 0), "", pid)
    # the two free terminals carry the module's main terminal blocks
    x_first = -a
    x_last = -(a if (s.n_cells - 2) % 2 == 0 else -a)
    for name, c, xb in (("neg", 0, x_first), ("pos", s.n_cells - 1, x_last)):
        pid = mb.add(f"main_terminal_{name}", "busbar",
                     chamfered_box((xb - bw / 2, H2 + tl, zm[c] - ext), (xb + bw / 2, y_front + 6.0, zm[c] + ext),
                                   0.0, step / 2, breaks))
        for dx, tag in ((-bw / 4, "a"), (bw / 4, "b")):
            pts.add(f"weld_main_{name}{tag}", (xb + dx, y_front + 6.0, zm[c]), (0, 1, 0), "", pid)

    if s.strap_count:
        ts, sw = s.strap_thickness_mm, s.strap_width_mm
        ys = np.linspace(-H2, H2, s.strap_count + 2)[1:-1]
        for sx, side in ((+1, "px"), (-1, "nx")):
            for k, yk in enumerate(ys):
                x_in, x_out = sx * W2, sx * (W2 + ts)
                pid = mb.add(f"strap_{side}{k}", "strap",
                             chamfered_box((min(x_in, x_out), yk - sw / 2, zb), (max(x_in, x_out), yk + sw / 2, zt),
                                           0.0, step, breaks))
                for end, z in (("bottom", zb + 3.0), ("top", zt - 3.0)):
                    path = f"seam_strap_{side}{k}_{end}"
                    for j, dy in enumerate((-sw / 3, 0.0, sw / 3)):
                        pts.add(f"{path}_{j}", (x_out, yk + dy, z), (sx, 0, 0), path, pid)
    if s.housing:
        th = s.housing_thickness_mm
        for sx, side in ((+1, "px"), (-1, "nx")):
            x_in, x_out = sx * (W2 + 0.5), sx * (W2 + 0.5 + th)
            pid = mb.add(f"side_plate_{side}", "housing",
                         chamfered_box((min(x_in, x_out), -H2, zb), (max(x_in, x_out), H2, zt), 0.0, step, breaks))
            for end, z in (("bottom", zb + 3.0), ("top", zt - 3.0)):
                path = f"seam_side_{side}_{end}"
                for j, y in enumerate(np.linspace(-H2 + 8, H2 - 8, 5)):
                    pts.add(f"{path}_{j}", (x_out, y, z), (sx, 0, 0), path, pid)
            if sx > 0:  # milling path: a vertical cut down the middle of the +x housing plate
                for j, z in enumerate(np.arange(zb + 10.0, zt - 9.99, 10.0)):
                    pts.add(f"mill_side_px_{j:02d}", (x_out, 0.0, z), (1, 0, 0), "mill_side_px", pid)
    else:  # milling path across the top end plate (the pouch module's housing face)
        for j, x in enumerate(np.arange(-W2 + 10.0, W2 - 9.99, 10.0)):
            pts.add(f"mill_top_{j:02d}", (x, -H2 / 2, zt + Tp), (0, 0, 1), "mill_top_plate", top)

    if (conn := connector_mesh(s, zt + Tp)) is not None:
        mb.add("connector", "connector", conn)
    return finish(s, mb, pts, cell_z)
