"""The true deformation of a module: per-cell thickness changes (which lengthen or shorten the
vertical stack) and a smooth outward bulge of the stack's side faces.

Rules by part kind: the bottom end plate stays put; the top end plate moves up rigidly by the
stack length change; everything between (cells, terminals, busbars, straps, housing plates)
follows the stack's piecewise-linear z map (each cell scaled by its own factor, gaps kept) and
the bulge. The map is continuous across parts, so points on a seam move consistently.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
    """

    cell_scales: np.ndarray
    z_ref: np.ndarray
    z_def: np.ndarray
    stack_bottom: float
    stack_top: float
    half_width: float
    half_height: float
    bulge: np.ndarray

    @property
    def stack_length_change_mm(self) -> float:
        return float(self.z_def[-1] - self.z_ref[-1])

    def z_shift(self, z: np.ndarray) -> np.ndarray:
        """Vertical displacement of the stack map at reference heights ``z`` (any shape)."""
        return np.interp(z, self.z_ref, self.z_def - self.z_ref)

    def displacement(self, points: np.ndarray, kinds: np.ndarray) -> np.ndarray:
        """Displacement (K, 3) of reference points (K, 3) on parts of the given kinds (K,)."""
        P = np.asarray(points, float)
        kinds = np.asarray(kinds)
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
        top = kinds == "end_plate_top"
        D[top] = 0.0
        D[top, 2] = self.stack_length_change_mm
        return D

    def apply(self, points: np.ndarray, kinds: np.ndarray) -> np.ndarray:
        """Deformed positions (K, 3) of reference points (K, 3) on parts of the given kinds (K,)."""
        return np.asarray(points, float) + self.displacement(points, kinds)


def draw_deformation(spec: ModuleSpec, cell_z: np.ndarray, config: SimConfig,
                     rng: np.random.Generator) -> Deformation:
    """Draw cell thickness factors in ``1 +- thickness_tolerance`` (a Beta law whose mean is
    ``swelling_bias * tolerance``) and the four face bulge amplitudes."""
    tol = config.thickness_tolerance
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
    return Deformation(scales, z_ref, z_def, float(z_ref[0]), float(z_ref[-1]),
                       spec.cell_width_mm / 2, spec.cell_height_mm / 2, bulge)
