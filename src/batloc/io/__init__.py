"""Readers and writers for the contract's files (``../shared/SPEC.md``).

Every reader validates its input and raises :class:`~batloc.errors.InputError`
with a one-line message that names the file and the problem. Every writer is
atomic: it writes a temporary file beside the target and renames it, so no
half-written output is ever left behind.

All coordinates are millimetres. The data types the readers return live in
:mod:`batloc.types` and are re-exported here for callers.

=================  ==========================================================
module             holds
=================  ==========================================================
``_atomic``        :func:`atomic_path`, :func:`write_text_atomic`, :func:`write_json_atomic`,
                   :func:`write_together`, :func:`output_lock`
``_checks``        the shared input checks (existence, suffix, header, truncation, units)
``_clouds``        :func:`read_cloud`, :func:`write_cloud` (``.ply``, ``.pcd``, ``.xyz``)
``_meshes``        :func:`read_mesh`, :func:`write_mesh`, :func:`read_reference_input`
``_points``        :func:`read_points`, :func:`write_points`, :func:`read_matrix_txt`
``_calibration``   :func:`read_calibration`, :func:`write_calibration`
``_folders``       views (``views.json``) and calibration captures (``captures.json``)
=================  ==========================================================
"""
from __future__ import annotations

from ..types import Board, Calibration, CaptureSet, Cloud, SupportPoints, ViewSet
from ._atomic import atomic_path, output_lock, write_json_atomic, write_text_atomic, write_together
from ._calibration import read_calibration, write_calibration
from ._checks import MIN_EXTENT_MM
from ._clouds import CLOUD_EXTS, MAX_CLOUD_POINTS, read_cloud, write_cloud
from ._folders import read_capture, read_captures, read_views, write_capture, write_captures, write_views
from ._meshes import MESH_EXTS, read_mesh, read_reference_input, write_mesh
from ._points import read_matrix_txt, read_points, write_points

__all__ = [
    "Cloud",
    "SupportPoints",
    "Calibration",
    "ViewSet",
    "CaptureSet",
    "Board",
    "MIN_EXTENT_MM",
    "CLOUD_EXTS",
    "MESH_EXTS",
    "MAX_CLOUD_POINTS",
    "atomic_path",
    "write_text_atomic",
    "write_json_atomic",
    "write_together",
    "output_lock",
    "read_cloud",
    "write_cloud",
    "read_mesh",
    "write_mesh",
    "read_reference_input",
    "read_points",
    "write_points",
    "read_calibration",
    "write_calibration",
    "read_views",
    "write_views",
    "read_captures",
    "read_capture",
    "write_capture",
    "write_captures",
    "read_matrix_txt",
]
