"""The core data types: clouds, support points, calibration, views and calibration captures.

Plain frozen dataclasses, free of file formats: :mod:`batloc.io` reads and writes them, the
algorithm modules take and return them. All lengths are millimetres. Frames follow the
package rule: ``a_to_b`` (or ``T_a_to_b``) maps coordinates in frame ``a`` to frame ``b``
(``p_b = T[:3, :3] @ p_a + T[:3, 3]``).

>>> import numpy as np
>>> c = Cloud(np.zeros((4, 3)))
>>> len(c), c.subset([0, 1]).points.shape
(4, (2, 3))
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["Cloud", "SupportPoints", "Calibration", "ViewSet", "Board", "CaptureSet"]


@dataclass(frozen=True)
class Cloud:
    """A point cloud, mm, in whatever frame its producer names (a capture: the camera frame).

    Attributes
    ----------
    points : ndarray, shape (N, 3), mm
    normals : ndarray, shape (N, 3), unit vectors, or None
    colors : ndarray, shape (N, 3), RGB in [0, 1], or None
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, idx) -> Cloud:
        """The points (and their normals and colours) selected by ``idx`` (an index array or a mask)."""
        return Cloud(
            self.points[idx],
            None if self.normals is None else self.normals[idx],
            None if self.colors is None else self.colors[idx],
        )


@dataclass(frozen=True)
class SupportPoints:
    """Planned support points, in the reference (CAD) frame, mm.

    Attributes
    ----------
    ids : tuple of str, length N
        Unique point ids.
    xyz : ndarray, shape (N, 3), mm
    normals : ndarray, shape (N, 3), unit vectors, or None
    paths : tuple of str, length N, or None
        Milling path name per point, ``''`` where none.
    """

    ids: tuple[str, ...]
    xyz: np.ndarray
    normals: np.ndarray | None = None
    paths: tuple[str, ...] | None = None

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class Calibration:
    """Camera calibration; either matrix may be missing where it is not needed.

    Attributes
    ----------
    camera_to_robot : ndarray, shape (4, 4), or None
        Rigid, mm: camera frame -> robot base frame (hand-eye).
    object_to_camera : ndarray, shape (4, 4), or None
        Rigid, mm: turntable (object) frame at table angle 0 -> camera frame.
    extra : dict
        Any other keys of the calibration file, kept for writing back.
    """

    camera_to_robot: np.ndarray | None = None
    object_to_camera: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ViewSet:
    """A views folder: one capture file per turntable angle; captures load on demand.

    Iterating yields ``(angle_deg, Cloud)`` pairs in the camera frame (mm), one file at a time,
    so a ViewSet can go wherever an iterable of such pairs is accepted.

    Attributes
    ----------
    folder : Path
        The folder holding ``views.json``.
    angles_deg : tuple of float, length V
        Table angle of each capture, degrees.
    files : tuple of Path, length V
        The capture files (``.ply``, ``.pcd`` or ``.xyz``).
    """

    folder: Path
    angles_deg: tuple[float, ...]
    files: tuple[Path, ...]

    def __len__(self) -> int:
        return len(self.files)

    def load(self, i: int) -> Cloud:
        """Read capture ``i`` (:func:`batloc.io.read_cloud`: camera frame, mm)."""
        from .io._clouds import read_cloud  # the reader imports this module: load lazily

        return read_cloud(self.files[i])

    def __iter__(self) -> Iterator[tuple[float, Cloud]]:
        for i, a in enumerate(self.angles_deg):
            yield a, self.load(i)


@dataclass(frozen=True)
class Board:
    """A checkerboard.

    Attributes
    ----------
    inner_corners : tuple of int, (cols, rows)
        Inner-corner counts.
    square_mm : float
        Square edge length, mm.
    thickness_mm : float
        Board thickness, mm (the printed face sits this far above the mounting plane).
    """

    inner_corners: tuple[int, int]
    square_mm: float
    thickness_mm: float = 0.0

    def object_points(self) -> np.ndarray:
        """Inner-corner coordinates in the board frame (z=0 plane), shape (cols*rows, 3), row-major
        over rows then columns, as OpenCV's ``findChessboardCorners`` orders them."""
        cols, rows = self.inner_corners
        jj, ii = np.meshgrid(np.arange(cols), np.arange(rows))
        pts = np.zeros((rows * cols, 3))
        pts[:, 0] = jj.ravel() * self.square_mm
        pts[:, 1] = ii.ravel() * self.square_mm
        return pts


@dataclass(frozen=True)
class CaptureSet:
    """A calibration captures folder: organized ``.npz`` captures of a checkerboard.

    Exactly one of ``angles_deg`` (turntable calibration) and ``flange_to_robot`` (eye-to-hand
    calibration) is given.

    Attributes
    ----------
    folder : Path
        The folder holding ``captures.json``.
    board : Board
    files : tuple of Path, length C
    angles_deg : tuple of float, length C, or None
        Table angle of each capture, degrees.
    flange_to_robot : tuple of ndarray, each shape (4, 4), length C, or None
        Rigid, mm: robot flange frame -> robot base frame at each capture.
    """

    folder: Path
    board: Board
    files: tuple[Path, ...]
    angles_deg: tuple[float, ...] | None = None
    flange_to_robot: tuple[np.ndarray, ...] | None = None

    def __len__(self) -> int:
        return len(self.files)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Read capture ``i`` (:func:`batloc.io.read_capture`): ``xyz`` (H, W, 3) mm, ``rgb`` (H, W, 3) uint8."""
        from .io._folders import read_capture  # the reader imports this module: load lazily

        return read_capture(self.files[i])
