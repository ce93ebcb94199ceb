"""Point clouds: ``.ply``, ``.pcd`` and ``.xyz`` files, mm."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..types import Cloud
from ._atomic import atomic_path
from ._checks import _check_ext, _check_units, _looks_like, _ply_problem, _require_file

log = logging.getLogger(__package__)

__all__ = ["CLOUD_EXTS", "MAX_CLOUD_POINTS", "read_cloud", "write_cloud"]

CLOUD_EXTS = (".ply", ".pcd", ".xyz")
#: Largest cloud :func:`read_cloud` loads. A 50M-point PLY with normals takes ~3 GB while it is
#: read (Open3D's arrays and NumPy's float64 copies); 20M points run end to end within ~2.8 GB
#: (bench/results/large_input.md). Larger files are refused from their header, before loading.
MAX_CLOUD_POINTS = 50_000_000



def _check_finite(path: Path, points: np.ndarray, *extra: np.ndarray | None):
    """Drop non-finite rows (logging the count); error when nothing is left."""
    good = np.all(np.isfinite(points), axis=1)
    n_bad = int((~good).sum())
    if n_bad == len(points):
        raise InputError(path, f"all {len(points)} points have NaN or inf coordinates")
    if n_bad:
        log.warning("%s: dropped %d of %d points with NaN/inf coordinates", path, n_bad, len(points))
        points = points[good]
        extra = tuple(None if e is None else e[good] for e in extra)
    return (points, *extra, n_bad)


def _read_xyz(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    try:
        data = np.loadtxt(path, dtype=float, comments="#", ndmin=2)
    except ValueError as e:
        raise InputError(path, f"not a readable .xyz file (expected 3 or 6 numbers a row): {e}") from None
    if data.size == 0:
        raise InputError(path, "has no points")
    if data.shape[1] not in (3, 6):
        raise InputError(path, f"has {data.shape[1]} columns, expected 3 (x y z) or 6 (x y z nx ny nz)")
    return data[:, :3], (data[:, 3:6] if data.shape[1] == 6 else None)


def _pcd_problem(path: Path) -> str | None:
    """Check a PCD body against its header (POINTS, SIZE, COUNT, DATA)."""
    with open(path, "rb") as f:
        raw = f.read(65536)
    hdr: dict[str, list[str]] = {}
    pos = 0
    for line in raw.split(b"\n"):
        pos += len(line) + 1
        parts = line.decode("latin-1").split()
        if not parts or parts[0].startswith("#"):
            continue
        hdr[parts[0].upper()] = parts[1:]
        if parts[0].upper() == "DATA":
            break
    if "DATA" not in hdr or "POINTS" not in hdr:
        return "not a PCD file (no POINTS/DATA header lines)"
    try:
        n = int(hdr["POINTS"][0])
        sizes = [int(v) for v in hdr.get("SIZE", [])]
        counts = [int(v) for v in hdr.get("COUNT", ["1"] * len(sizes))]
    except (ValueError, IndexError):
        return "corrupt PCD header"
    kind = hdr["DATA"][0].lower() if hdr["DATA"] else ""
    have = path.stat().st_size - pos
    if kind == "binary":
        need = n * sum(a * b for a, b in zip(sizes, counts))
        return None if have >= need else f"truncated: header needs {need} bytes of data, file has {have}"
    if kind == "ascii":
        with open(path, "rb") as f:
            f.seek(pos)
            rows = sum(1 for line in f if line.strip())
        return None if rows >= n else f"truncated: header declares {n} points, file has {rows}"
    return None


def _header_count(path: Path, ext: str) -> int | None:
    """Point count a PLY (``element vertex N``) or PCD (``POINTS N``) header declares."""
    with open(path, "rb") as f:
        head = f.read(4096).decode("latin-1")
    for line in head.splitlines():
        parts = line.split()
        if ext == ".ply" and parts[:2] == ["element", "vertex"] and len(parts) == 3:
            return int(parts[2]) if parts[2].isdigit() else None
        if ext == ".pcd" and parts[:1] == ["POINTS"] and len(parts) == 2:
            return int(parts[1]) if parts[1].isdigit() else None
        if line.startswith("end_header") or line.startswith("DATA"):
            break
    return None


def read_cloud(path: str | Path, *, check_units: bool = True, max_points: int = MAX_CLOUD_POINTS) -> Cloud:
    """Read a point cloud (``.ply``, ``.pcd``, ``.xyz``) in mm.

    Rows with NaN/inf are dropped (a warning gives the count). Raises
    :class:`InputError` for a missing, empty, unreadable, all-NaN or metre-scale file, and for
    one of more than ``max_points`` points (PLY/PCD: from the header, before reading the data).
    """
    path = _require_file(Path(path), "point cloud")
    ext = path.suffix.lower()
    _check_ext(path, CLOUD_EXTS, "point cloud")
    normals = colors = None
    if ext == ".xyz":
        pts, normals = _read_xyz(path)
    else:
        if not _looks_like(path, ext):
            raise InputError(path, f"is not a {ext} file (bad header)")
        declared = _header_count(path, ext)
        if declared is not None and declared > max_points:
            _too_many(path, declared, max_points)
        problem = _ply_problem(path) if ext == ".ply" else _pcd_problem(path)
        if problem:
            raise InputError(path, problem)
        import open3d as o3d

        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            pcd = o3d.io.read_point_cloud(str(path), format="auto", remove_nan_points=False,
                                          remove_infinite_points=False)
        pts = np.asarray(pcd.points, dtype=float)
        if len(pts) == 0:
            raise InputError(path, f"no points could be read (empty, truncated or corrupt {ext})")
        if declared is not None and declared != len(pts):
            raise InputError(path, f"truncated or corrupt {ext}: header says {declared} points, "
                             f"{len(pts)} could be read")
        normals = np.asarray(pcd.normals, dtype=float) if pcd.has_normals() else None
        colors = np.asarray(pcd.colors, dtype=float) if pcd.has_colors() else None
    if len(pts) > max_points:
        _too_many(path, len(pts), max_points)
    pts, normals, colors, _ = _check_finite(path, pts, normals, colors)
    if check_units:
        _check_units(path, pts)
    return Cloud(np.ascontiguousarray(pts), normals, colors)


def _too_many(path: Path, n: int, max_points: int):
    raise InputError(path, f"has {n:,} points, more than the {max_points:,} batloc reads; decimate or "
                     "crop it first (e.g. Open3D's voxel_down_sample at 0.5 mm)")


def write_cloud(path: str | Path, cloud: Cloud | np.ndarray, normals: np.ndarray | None = None,
                *, binary: bool = True) -> None:
    """Write a point cloud atomically (format from the suffix: ``.ply``, ``.pcd``, ``.xyz``)."""
    path = Path(path)
    if isinstance(cloud, Cloud):
        pts, normals, colors = cloud.points, cloud.normals if normals is None else normals, cloud.colors
    else:
        pts, colors = np.asarray(cloud, dtype=float), None
    ext = path.suffix.lower()
    _check_ext(path, CLOUD_EXTS, "point cloud")
    with atomic_path(path) as tmp:
        if ext == ".xyz":
            data = pts if normals is None else np.hstack([pts, normals])
            np.savetxt(tmp, data, fmt="%.6f")
        else:
            import open3d as o3d

            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(pts, dtype=float)))
            if normals is not None:
                pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=float))
            if colors is not None:
                pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=float))
            if not o3d.io.write_point_cloud(str(tmp), pcd, write_ascii=not binary):
                raise OSError(f"{path}: Open3D could not write the point cloud")
