"""The parametric CAD's container: mesh with part labels, support points, and the rigid-part
data of modules whose cells do not deform (canonical CAD frame, mm)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._config import ModuleSpec
from ._mesh import MeshBuilder, Part

__all__ = ["ModuleGeometry", "Points", "connector_mesh", "finish"]


@dataclass(frozen=True)
class ModuleGeometry:
    """The undeformed CAD model and its support points (canonical CAD frame, mm).

    Attributes
    ----------
    spec : ModuleSpec
    vertices : ndarray, shape (n, 3)
    triangles : ndarray, shape (m, 3)
    triangle_part : ndarray, shape (m,), index into ``parts``
    vertex_part : ndarray, shape (n,)
    parts : tuple of Part
    cell_z : ndarray, shape (n_cells, 2), bottom and top z of each cell
    point_ids, point_paths : tuple of str, length N
    point_xyz, point_normals : ndarray, shape (N, 3)
    point_part : ndarray, shape (N,), the part each support point sits on
    part_anchor : ndarray, shape (n_parts, 3), or None
        Rigid parts (cylindrical cells and their strips): the point whose deformation moves the
        whole part; NaN rows for parts that follow the deformation map point by point.
    part_row, part_col : ndarray, shape (n_parts,) int, or None
        The holder row / column whose cell's axial seating moves the part along y (-1: none;
        ``part_col == -1`` with a row: interpolated along x between that row's cells).
    column_x : ndarray, shape (cells_per_row,), or None, x of the cell columns
    """

    spec: ModuleSpec
    vertices: np.ndarray
    triangles: np.ndarray
    triangle_part: np.ndarray
    vertex_part: np.ndarray
    parts: tuple[Part, ...]
    cell_z: np.ndarray
    point_ids: tuple[str, ...]
    point_xyz: np.ndarray
    point_normals: np.ndarray
    point_paths: tuple[str, ...]
    point_part: np.ndarray
    part_anchor: np.ndarray | None = None
    part_row: np.ndarray | None = None
    part_col: np.ndarray | None = None
    column_x: np.ndarray | None = None

    @property
    def part_kinds(self) -> np.ndarray:
        """Kind of every part, shape (n_parts,), str."""
        return np.array([p.kind for p in self.parts])


class Points:
    def __init__(self) -> None:
        self.rows: list[tuple[str, tuple, tuple, str, int]] = []

    def add(self, pid: str, xyz, normal, path: str, part: int) -> None:
        self.rows.append((pid, tuple(map(float, xyz)), tuple(map(float, normal)), path, part))


def connector_mesh(spec: ModuleSpec, z_top: float):
    """The sense-line connector on the top end plate's outer face (``z_top``), off centre towards
    +x and +y (clear of the support points there), as a mesh for part kind ``connector`` (it moves
    with the top end plate); None when ``spec.connector`` is off."""
    if not spec.connector:
        return None
    from ._mesh import chamfered_box

    sx, sy, sz = spec.connector_size_mm
    x0, y0 = 0.35 * spec.cell_width_mm / 2, 0.1 * spec.cell_height_mm / 2
    return chamfered_box((x0, y0, z_top), (x0 + sx, y0 + sy, z_top + sz), 0.0, spec.mesh_step_mm)


def finish(spec: ModuleSpec, mb: MeshBuilder, pts: Points, cell_z: np.ndarray, **rigid) -> ModuleGeometry:
    """The :class:`ModuleGeometry` of the parts in ``mb`` and the points in ``pts``."""
    V, F, tri_part, vert_part = mb.build()
    ids, xyz, nrm, paths, ppart = zip(*pts.rows)
    return ModuleGeometry(spec, V, F, tri_part, vert_part, tuple(mb.parts), cell_z, tuple(ids),
                          np.array(xyz), np.array(nrm), tuple(paths), np.array(ppart, np.int32), **rigid)
