"""Triangle-mesh primitives for the parametric CAD: chamfered boxes tessellated finely enough
that a smooth deformation of their vertices stays accurate, and cylinders. A
:class:`MeshBuilder` collects parts and labels every triangle with its part id.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["MeshBuilder", "Part", "box", "chamfered_box", "cylinder", "cylinder_y"]


@dataclass(frozen=True)
class Part:
    """One labelled part of a mesh: ``name`` is unique, ``kind`` selects its deformation rule."""

    name: str
    kind: str


def _levels(a: float, b: float, step: float, breaks=()) -> np.ndarray:
    """Sorted levels from ``a`` to ``b`` at most ``step`` apart, including every break inside."""
    n = max(1, int(np.ceil((b - a) / step - 1e-9)))
    lv = np.concatenate([np.linspace(a, b, n + 1), [z for z in breaks if a < z < b]])
    lv = np.unique(np.round(lv, 9))
    return lv


def _loop(x0, x1, y0, y1, nx: int, ny: int, xs=None) -> np.ndarray:
    """Counter-clockwise (seen from +z) perimeter of a rectangle, ``2*(nx+ny)`` points (x, y)
    (``xs``: the x levels, ``nx + 1`` of them; default evenly spaced)."""
    xs = np.linspace(x0, x1, nx + 1) if xs is None else xs
    ys = np.linspace(y0, y1, ny + 1)
    return np.concatenate([
        np.c_[xs[:-1], np.full(nx, y0)],
        np.c_[np.full(ny, x1), ys[:-1]],
        np.c_[xs[::-1][:-1], np.full(nx, y1)],
        np.c_[np.full(ny, x0), ys[::-1][:-1]],
    ])


def _grid(x0, x1, y0, y1, z, nx, ny, up: bool, xs=None):
    xs = np.linspace(x0, x1, nx + 1) if xs is None else xs
    ys = np.linspace(y0, y1, ny + 1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    V = np.c_[X.ravel(), Y.ravel(), np.full(X.size, z)]
    i, j = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    a = (i * (ny + 1) + j).ravel()
    b, c, d = a + (ny + 1), a + (ny + 2), a + 1
    F = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    if not up:
        F = F[:, ::-1]
    return V, F


def chamfered_box(lo, hi, chamfer: float = 0.0, step: float = 10.0, z_breaks=(), x_breaks=()):
    """Axis-aligned box with its horizontal edges (top and bottom rims) chamfered.

    Parameters
    ----------
    lo, hi : array-like, shape (3,)
        Opposite corners (mm).
    chamfer : float
        Chamfer size (mm) of the top and bottom rims (0: a plain box).
    step : float
        Maximum edge length of the tessellation (mm).
    z_breaks : sequence of float
        Extra z levels to put vertex rings at (e.g. where a deformation is not smooth).
    x_breaks : sequence of float
        Extra x levels to put vertices at (plain boxes only: ignored when ``chamfer > 0``).

    Returns
    -------
    V : ndarray, shape (n, 3)
    F : ndarray, shape (m, 3), outward-facing (counter-clockwise) triangles
    """
    (x0, y0, z0), (x1, y1, z1) = np.asarray(lo, float), np.asarray(hi, float)
    c = float(min(chamfer, 0.45 * min(x1 - x0, y1 - y0, z1 - z0)))
    nx = max(1, int(np.ceil((x1 - x0) / step - 1e-9)))
    ny = max(1, int(np.ceil((y1 - y0) / step - 1e-9)))
    xs = None
    if len(x_breaks) and c == 0:
        xs = _levels(x0, x1, step, x_breaks)
        nx = len(xs) - 1
    rings = [(z0, c)] if c > 0 else []
    rings += [(z, 0.0) for z in _levels(z0 + c, z1 - c, step, z_breaks)]
    rings += [(z1, c)] if c > 0 else []
    loops = [np.c_[_loop(x0 + d, x1 - d, y0 + d, y1 - d, nx, ny, xs), np.full(2 * (nx + ny), z)] for z, d in rings]
    n = 2 * (nx + ny)
    Vs, Fs, off = [], [], 0
    for k, L in enumerate(loops):
        Vs.append(L)
        if k:
            i = np.arange(n)
            lo_i, lo_j = off - n + i, off - n + (i + 1) % n
            up_i, up_j = off + i, off + (i + 1) % n
            Fs += [np.c_[lo_i, lo_j, up_j], np.c_[lo_i, up_j, up_i]]
        off += n
    for z, up in ((z0, False), (z1, True)):
        Vg, Fg = _grid(x0 + c, x1 - c, y0 + c, y1 - c, z, nx, ny, up, xs)
        Vs.append(Vg)
        Fs.append(Fg + off)
        off += len(Vg)
    return np.concatenate(Vs), np.concatenate(Fs).astype(np.int64)


def cylinder(cx: float, cy: float, r: float, z0: float, z1: float, n: int = 32, step: float = 50.0):
    """Vertical closed cylinder (axis along z through ``(cx, cy)``), outward-facing triangles."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.c_[cx + r * np.cos(a), cy + r * np.sin(a)]
    zs = _levels(z0, z1, step)
    V = np.concatenate([np.c_[ring, np.full(n, z)] for z in zs] + [[[cx, cy, z0], [cx, cy, z1]]])
    i = np.arange(n)
    F = []
    for k in range(len(zs) - 1):
        lo_i, lo_j, up_i, up_j = k * n + i, k * n + (i + 1) % n, (k + 1) * n + i, (k + 1) * n + (i + 1) % n
        F += [np.c_[lo_i, lo_j, up_j], np.c_[lo_i, up_j, up_i]]
    cb, ct = len(V) - 2, len(V) - 1
    top = (len(zs) - 1) * n
    F += [np.c_[np.full(n, cb), (i + 1) % n, i], np.c_[np.full(n, ct), top + i, top + (i + 1) % n]]
    return V, np.concatenate(F).astype(np.int64)


def cylinder_y(cx: float, cz: float, r: float, y0: float, y1: float, n: int = 24, step: float = 50.0):
    """Closed cylinder with its axis along y through ``(cx, ., cz)``, outward-facing triangles."""
    V, F = cylinder(cx, cz, r, y0, y1, n, step)
    return V[:, [0, 2, 1]], F[:, ::-1].copy()  # swapping two axes mirrors: flip the winding


def box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """A plain axis-aligned box (8 vertices, 12 outward-facing triangles)."""
    return chamfered_box(lo, hi, 0.0, step=1e9)


class MeshBuilder:
    """Accumulates parts into one mesh with a part id per triangle (ids index :attr:`parts`)."""

    def __init__(self) -> None:
        self._V: list[np.ndarray] = []
        self._F: list[np.ndarray] = []
        self._ids: list[np.ndarray] = []
        self.parts: list[Part] = []
        self._n = 0

    def add(self, name: str, kind: str, mesh: tuple[np.ndarray, np.ndarray]) -> int:
        """Add a part; returns its id."""
        V, F = mesh
        pid = len(self.parts)
        self.parts.append(Part(name, kind))
        self._V.append(np.asarray(V, float))
        self._F.append(np.asarray(F, np.int64) + self._n)
        self._ids.append(np.full(len(F), pid, np.int32))
        self._n += len(V)
        return pid

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Returns ``(V (n,3), F (m,3), part id per triangle (m,), part id per vertex (n,))``."""
        V = np.concatenate(self._V)
        F = np.concatenate(self._F)
        tri_part = np.concatenate(self._ids)
        vert_part = np.empty(len(V), np.int32)
        vert_part[F.ravel()] = np.repeat(tri_part, 3)
        return V, F, tri_part, vert_part
