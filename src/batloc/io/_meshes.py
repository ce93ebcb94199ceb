"""Triangle meshes (``.stl``, ``.obj``, ``.ply`` with faces, mm) and the reference input, mesh or cloud."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..cad import CAD_SUFFIXES, read_cad
from ..errors import InputError
from ._atomic import atomic_path
from ._checks import _check_ext, _check_units, _looks_like, _ply_problem, _require_file
from ._clouds import read_cloud

__all__ = ["MESH_EXTS", "read_mesh", "write_mesh", "read_reference_input"]

MESH_EXTS = (".stl", ".obj", ".ply")



def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (``.stl``, ``.obj``, ``.ply`` with faces; STEP/IGES through the optional
    extra ``batloc[cad]``, tessellated by :func:`batloc.cad.read_cad`).

    Returns
    -------
    vertices : ndarray, shape (V, 3), mm
    triangles : ndarray, shape (F, 3), int
    """
    if Path(path).suffix.lower() in CAD_SUFFIXES:
        return read_cad(path)
    path = _require_file(Path(path), "mesh")
    _check_ext(path, MESH_EXTS, "mesh")
    ext = path.suffix.lower()
    if ext == ".ply" and not _looks_like(path, ".ply"):
        raise InputError(path, "is not a .ply file (bad header)")
    if ext == ".ply" and (problem := _ply_problem(path)):
        raise InputError(path, problem)
    if ext == ".stl":
        with open(path, "rb") as f:
            head = f.read(84)
        if not head.lstrip().lower().startswith(b"solid") and len(head) == 84:
            n_tri = int.from_bytes(head[80:84], "little")
            if path.stat().st_size < 84 + 50 * n_tri:
                raise InputError(path, f"truncated binary STL: header says {n_tri} triangles, "
                                 f"file holds {(path.stat().st_size - 84) // 50}")
        elif len(head) < 84 and not head.lstrip().lower().startswith(b"solid"):
            raise InputError(path, "is not an STL file (too short)")
    import open3d as o3d

    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(str(path))
    V = np.asarray(mesh.vertices, dtype=float)
    F = np.asarray(mesh.triangles, dtype=np.int64)
    if len(V) == 0 or len(F) == 0:
        raise InputError(path, f"no triangles could be read (empty, truncated or corrupt {ext})")
    if not np.all(np.isfinite(V)):
        raise InputError(path, "mesh vertices contain NaN or inf")
    _check_units(path, V)
    return V, F


def write_mesh(path: str | Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """Write a triangle mesh atomically (binary STL, OBJ or PLY from the suffix)."""
    import open3d as o3d

    path = Path(path)
    _check_ext(path, MESH_EXTS, "mesh")
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(vertices, float)),
                                     o3d.utility.Vector3iVector(np.asarray(triangles, np.int32)))
    mesh.compute_triangle_normals()
    mesh.compute_vertex_normals()
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh):
            raise OSError(f"{path}: Open3D could not write the mesh")


def read_reference_input(path: str | Path) -> tuple[str, object]:
    """Read a reference input: ``("mesh", (V, F))`` or ``("cloud", Cloud)`` (a PLY without faces,
    or a PCD/XYZ, is a scanned reference)."""
    path = Path(path)
    ext = path.suffix.lower()
    if ext in (".stl", ".obj") + CAD_SUFFIXES:
        return "mesh", read_mesh(path)
    if ext == ".ply":
        _require_file(path, "reference")
        if not _looks_like(path, ".ply"):
            raise InputError(path, "is not a .ply file (bad header)")
        with open(path, "rb") as f:
            head = f.read(4096).split(b"end_header")[0].decode("latin-1")
        has_faces = any(l.startswith("element face") and int(l.split()[-1]) > 0
                        for l in head.splitlines() if l.startswith("element face"))
        return ("mesh", read_mesh(path)) if has_faces else ("cloud", read_cloud(path))
    if ext in (".pcd", ".xyz"):
        return "cloud", read_cloud(path)
    raise InputError(path, f"unsupported reference format {path.suffix!r}; use .stl, .obj, .ply, .pcd, .xyz, "
                     "or .step/.stp/.iges/.igs with batloc[cad]")
