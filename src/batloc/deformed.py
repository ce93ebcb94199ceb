"""The deformed model as a mesh (``batloc localize --deformed-mesh OUT.ply``), for a robot
simulation: the reference mesh's own triangles, each vertex carried by the fitted deformation
onto the scanned module, in the robot frame (the camera frame where the calibration has no
``camera_to_robot``). See ``docs/engagement.md``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["DeformedMesh", "deformed_mesh", "write_deformed_mesh"]


@dataclass(frozen=True)
class DeformedMesh:
    """The reference mesh on the deformed module (mm).

    Attributes
    ----------
    vertices : ndarray, shape (V, 3)
        Row for row the reference mesh's vertices, deformed, in ``frame``; (0, 3) for a rejected
        result (the robot gets no coordinates from it).
    triangles : ndarray of int, shape (F, 3)
        The reference mesh's triangles, unchanged; (0, 3) when ``vertices`` is empty.
    frame : {"robot", "camera"}
        ``robot`` (at the result's table angle) where the calibration gives ``camera_to_robot``.
    deformed : bool
        False with ``--stages rigid``: the vertices are only rigidly placed.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    frame: str
    deformed: bool


def deformed_mesh(result, vertices: np.ndarray, triangles: np.ndarray, calibration=None) -> DeformedMesh:
    """Carry the reference mesh onto the scanned module with the result's fitted deformation.

    Each vertex goes reference -> camera by ``result.reference_to_camera`` (the rigid pose), then
    through the fitted field (``result.extras["deform"]``: BCPD++ and the along-stack shift, the
    same map the support points and paths follow), then camera -> robot by the calibration, as the
    support points are (:func:`batloc.pipeline.to_frames`).

    Parameters
    ----------
    result : LocalizationResult
        From :func:`batloc.localize`.
    vertices : ndarray, shape (V, 3)
        The reference mesh's vertices, reference frame, mm.
    triangles : ndarray of int, shape (F, 3)
    calibration : Calibration, optional
        The one the result was computed with.

    Returns
    -------
    DeformedMesh
    """
    from .pipeline import to_frames
    from .transforms import apply

    has_robot = calibration is not None and calibration.camera_to_robot is not None
    frame = "robot" if has_robot else "camera"
    deform = result.extras.get("deform")
    if not result.localized:
        return DeformedMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), frame, deform is not None)
    X = apply(np.asarray(result.reference_to_camera, float), np.asarray(vertices, float))
    if deform is not None:
        X = np.asarray(deform(X), float)
    if has_robot:
        X = to_frames((), X, X, np.zeros(len(X)), calibration, result.table_angle_deg).robot
    return DeformedMesh(X, np.asarray(triangles, np.int64), frame, deform is not None)


def write_deformed_mesh(path: str | Path, mesh: DeformedMesh) -> None:
    """Write ``mesh`` atomically (``.ply``, ``.stl`` or ``.obj`` from the suffix); an empty one (a
    rejected result) as a valid file with no vertices, so no earlier run's mesh is left in its place."""
    from .io import atomic_path, write_mesh

    path = Path(path)
    if len(mesh.vertices):
        write_mesh(path, mesh.vertices, mesh.triangles)
        return
    ext = path.suffix.lower()
    with atomic_path(path) as tmp:
        if ext == ".stl":
            Path(tmp).write_bytes(b"batloc: rejected, no deformed mesh".ljust(80, b" ") + (0).to_bytes(4, "little"))
        elif ext == ".obj":
            Path(tmp).write_text("# batloc: rejected result, no deformed mesh\n")
        else:
            Path(tmp).write_text("ply\nformat ascii 1.0\ncomment batloc: rejected result, no deformed mesh\n"
                                 "element vertex 0\nproperty float x\nproperty float y\nproperty float z\n"
                                 "element face 0\nproperty list uchar int vertex_indices\nend_header\n")
