"""The true deformation of a module: per-cell thickness changes (which lengthen or shorten the
vertical stack) and a smooth outward bulge of the stack's side faces.

Rules by part kind: the bottom end plate stays put; the top end plate moves up rigidly by the
stack length change; everything between (cells, terminals, busbars, straps, housing plates)
follows the stack's piecewise-linear z map (each cell scaled by its own factor, gaps kept) and
the bulge. The map is continuous across parts, so points on a seam move consistently.

Cylindrical modules (rows of rigid round cells in a holder): the row pitch is the stack's "cell
thickness" (its tolerance scaled by ``ModuleSpec.tolerance_scale``), there is no bulge, each
cell and strip translates rigidly with the map at its centre (its anchor), and each cell sits
``+- cell_axial_mm`` deeper or higher in the holder (along y; a row's strip follows its cells,
piecewise linear along x between them).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..transforms import unit
from ._config import ModuleSpec, SimConfig

__all__ = ["Deformation", "draw_deformation"]


@dataclass(frozen=True)
class Deformation:
    """Parameters of the true deformation (reference frame, mm).

    Attributes
    ----------
    cell_scales : ndarray, shape (n_cells,), thickness factor of each cell
    z_ref, z_def : ndarray, shape (k,), knots of the stack's z map (reference -> deformed)
    stack_bottom, stack_top : float, z of the undeformed stack's ends
    half_width, half_height : float, half the cell width (x) and height (y)
    bulge : ndarray, shape (4,), outward bulge amplitude of the +x, -x, +y, -y faces at mid-stack
    part_anchor : ndarray, shape (n_parts, 3), or None
        Rigid parts move by the map at their anchor (NaN rows: the part follows the map).
    part_row, part_col : ndarray, shape (n_parts,) int, or None
        Where the part's axial (y) offset comes from: ``cell_axial[row, col]``; ``col == -1``:
        interpolated along x between the row's cells at ``column_x``; ``row == -1``: none.
    column_x : ndarray, shape (k,), or None
    cell_axial : ndarray, shape (n_rows, k), or None, axial offset of each cell (mm, along +y)
    """

    cell_scales: np.ndarray
    z_ref: np.ndarray
    z_def: np.ndarray
    stack_bottom: float
    stack_top: float
    half_width: float
    half_height: float
    bulge: np.ndarray
    part_anchor: np.ndarray | None = None
    part_row: np.ndarray | None = None
    part_col: np.ndarray | None = None
    column_x: np.ndarray | None = None
    cell_axial: np.ndarray | None = None

    @property
    def stack_length_change_mm(self) -> float:
        return float(self.z_def[-1] - self.z_ref[-1])

    def z_shift(self, z: np.ndarray) -> np.ndarray:
        """Vertical displacement of the stack map at reference heights ``z`` (any shape)."""
        return np.interp(z, self.z_ref, self.z_def - self.z_ref)

    def displacement(self, points: np.ndarray, kinds: np.ndarray, parts: np.ndarray | None = None) -> np.ndarray:
        """Displacement (K, 3) of canonical-frame points (K, 3) on parts of the given kinds (K,)
        and ids (K,); ``parts`` is needed only where the module has rigid parts."""
        P = np.asarray(points, float)
        kinds = np.asarray(kinds)
        D = self._smooth(P, kinds)
        if self.part_anchor is None:
            return D
        if parts is None:
            raise ValueError("this module has rigid parts: pass the part id of every point")
        parts = np.asarray(parts, np.int64)
        A = self.part_anchor[parts]
        rigid = np.isfinite(A[:, 0])
        D[rigid] = self._smooth(A[rigid], kinds[rigid])
        row, col = self.part_row[parts], self.part_col[parts]
        fixed = row >= 0
        D[fixed & (col >= 0), 1] += self.cell_axial[row[fixed & (col >= 0)], col[fixed & (col >= 0)]]
        for r in np.unique(row[fixed & (col < 0)]):
            sel = (row == r) & (col < 0)
            D[sel, 1] += np.interp(P[sel, 0], self.column_x, self.cell_axial[r])
        return D

    def _smooth(self, P: np.ndarray, kinds: np.ndarray) -> np.ndarray:
        """The part-kind rules of the stack map and the bulge (no rigid parts)."""
        u = np.clip(P[:, 0] / self.half_width, -1, 1)
        v = np.clip(P[:, 1] / self.half_height, -1, 1)
        w = np.clip((P[:, 2] - self.stack_bottom) / (self.stack_top - self.stack_bottom), 0, 1)
        phi = np.sin(np.pi * w)
        bx = np.where(u > 0, self.bulge[0], self.bulge[1])
        by = np.where(v > 0, self.bulge[2], self.bulge[3])
        D = np.zeros_like(P)
        D[:, 0] = bx * u * phi * (1 - v * v)
        D[:, 1] = by * v * phi * (1 - u * u)
        D[:, 2] = self.z_shift(P[:, 2])
        D[kinds == "end_plate_bottom"] = 0.0
        top = (kinds == "end_plate_top") | (kinds == "connector")  # the connector rides on the top plate
        D[top] = 0.0
        D[top, 2] = self.stack_length_change_mm
        return D

    def apply(self, points: np.ndarray, kinds: np.ndarray, parts: np.ndarray | None = None) -> np.ndarray:
        """Deformed positions (K, 3) of canonical-frame points (K, 3) on parts of the given kinds
        (K,) and ids (K,) (see :meth:`displacement`)."""
        return np.asarray(points, float) + self.displacement(points, kinds, parts)

    def jacobian(self, points: np.ndarray, kinds: np.ndarray, parts: np.ndarray | None = None,
                 h: float = 1e-3) -> np.ndarray:
        """Jacobian (K, 3, 3) of the deformed position w.r.t. the canonical position (central
        differences of step ``h`` mm, within each point's part)."""
        P = np.asarray(points, float)
        J = np.empty((len(P), 3, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            J[:, :, k] = (self.apply(P + e, kinds, parts) - self.apply(P - e, kinds, parts)) / (2 * h)
        return J

    def normals(self, points: np.ndarray, normals: np.ndarray, kinds: np.ndarray,
                parts: np.ndarray | None = None) -> np.ndarray:
        """Unit normals (K, 3) of the deformed surface at canonical points (K, 3) whose undeformed
        surface normals are ``normals`` (K, 3): ``J^-T n``, normalized."""
        J = self.jacobian(points, kinds, parts)
        n = np.linalg.solve(np.transpose(J, (0, 2, 1)), np.asarray(normals, float)[..., None])[..., 0]
        return unit(n)


def draw_deformation(spec: ModuleSpec, cell_z: np.ndarray, config: SimConfig,
                     rng: np.random.Generator, geometry=None) -> Deformation:
    """Draw cell thickness factors in ``1 +- thickness_tolerance * spec.tolerance_scale`` (a Beta
    law whose mean is ``swelling_bias * tolerance``) and the four face bulge amplitudes; for a
    cylindrical module (``geometry``: its ModuleGeometry) no bulge, the axial seating of each cell,
    and a row pitch never shrunk below the cell diameter + 0.2 mm."""
    tol = config.thickness_tolerance * spec.tolerance_scale
    mean = (1 + config.swelling_bias) / 2
    kappa = 4.0
    d = tol * (2 * rng.beta(kappa * mean, kappa * (1 - mean), spec.n_cells) - 1) if tol > 0 \
        else np.zeros(spec.n_cells)
    scales = 1.0 + d
    z_ref = cell_z.ravel()                       # bottom0, top0, bottom1, top1, ...
    seg = np.diff(z_ref)                         # cell, gap, cell, gap, ..., cell
    seg_def = seg.copy()
    seg_def[0::2] *= scales
    z_def = np.r_[z_ref[0], z_ref[0] + np.cumsum(seg_def)]
    bulge = rng.uniform(*config.bulge_mm, 4)
    if spec.kind != "cylindrical":
        return Deformation(scales, z_ref, z_def, float(z_ref[0]), float(z_ref[-1]),
                           spec.cell_width_mm / 2, spec.cell_height_mm / 2, bulge)
    scales = np.maximum(scales, (spec.cell_diameter_mm + 0.2) / spec.cell_thickness_mm)
    seg_def = seg.copy()
    seg_def[0::2] *= scales
    z_def = np.r_[z_ref[0], z_ref[0] + np.cumsum(seg_def)]
    axial = rng.uniform(-config.cell_axial_mm, config.cell_axial_mm, (spec.n_cells, spec.cells_per_row))
    g = geometry
    return Deformation(scales, z_ref, z_def, float(z_ref[0]), float(z_ref[-1]), spec.cell_width_mm / 2,
                       spec.cell_height_mm / 2, np.zeros(4), g.part_anchor, g.part_row, g.part_col, g.column_x, axial)
