"""Readers and writers for the contract's files (``../shared/SPEC.md``).

Every reader validates its input and raises :class:`~batloc.errors.InputError`
with a one-line message that names the file and the problem. Every writer is
atomic: it writes a temporary file beside the target and renames it, so no
half-written output is ever left behind.

All coordinates are millimetres.
"""
from __future__ import annotations

import contextlib
import csv
import json
import logging
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import InputError
from .transforms import check_rigid

log = logging.getLogger(__name__)

__all__ = [
    "Cloud",
    "SupportPoints",
    "Calibration",
    "ViewSet",
    "CaptureSet",
    "Board",
    "MIN_EXTENT_MM",
    "atomic_path",
    "write_text_atomic",
    "write_json_atomic",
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

#: A cloud or mesh whose bounding box is smaller than this (mm) is taken to be in metres.
MIN_EXTENT_MM = 2.0

CLOUD_EXTS = (".ply", ".pcd", ".xyz")
#: Largest cloud :func:`read_cloud` loads. A 50M-point PLY with normals takes ~3 GB while it is
#: read (Open3D's arrays and NumPy's float64 copies); 20M points run end to end within ~2.8 GB
#: (bench/results/large_input.md). Larger files are refused from their header, before loading.
MAX_CLOUD_POINTS = 50_000_000
MESH_EXTS = (".stl", ".obj", ".ply")


# --------------------------------------------------------------------------- types
@dataclass(frozen=True)
class Cloud:
    """A point cloud in mm.

    Attributes
    ----------
    points : ndarray, shape (N, 3)
    normals : ndarray, shape (N, 3) or None
    colors : ndarray, shape (N, 3) in [0, 1] or None
    """

    points: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, idx) -> "Cloud":
        return Cloud(
            self.points[idx],
            None if self.normals is None else self.normals[idx],
            None if self.colors is None else self.colors[idx],
        )


@dataclass(frozen=True)
class SupportPoints:
    """Planned support points (reference frame, mm).

    Attributes
    ----------
    ids : tuple of str, length N (unique)
    xyz : ndarray, shape (N, 3)
    normals : ndarray, shape (N, 3) or None
    paths : tuple of str or None (milling path name per point, '' where none)
    """

    ids: tuple[str, ...]
    xyz: np.ndarray
    normals: np.ndarray | None = None
    paths: tuple[str, ...] | None = None

    def __len__(self) -> int:
        return len(self.ids)


@dataclass(frozen=True)
class Calibration:
    """Camera calibration: either matrix may be missing where not needed."""

    camera_to_robot: np.ndarray | None = None
    object_to_camera: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class ViewSet:
    """A views folder: one capture file per turntable angle (camera frame, mm)."""

    folder: Path
    angles_deg: tuple[float, ...]
    files: tuple[Path, ...]

    def __len__(self) -> int:
        return len(self.files)

    def load(self, i: int) -> Cloud:
        return read_cloud(self.files[i])

    def __iter__(self) -> Iterator[tuple[float, Cloud]]:
        for i, a in enumerate(self.angles_deg):
            yield a, self.load(i)


@dataclass(frozen=True)
class Board:
    """A checkerboard: inner corners (cols, rows), square size and thickness in mm."""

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
    """A calibration captures folder (turntable: ``angles_deg``; eye-to-hand: ``flange_to_robot``)."""

    folder: Path
    board: Board
    files: tuple[Path, ...]
    angles_deg: tuple[float, ...] | None = None
    flange_to_robot: tuple[np.ndarray, ...] | None = None

    def __len__(self) -> int:
        return len(self.files)

    def load(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        return read_capture(self.files[i])


# --------------------------------------------------------------------------- atomic writes
@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); rename it onto ``path`` on success.

    On any exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent or ".")
    os.close(fd)
    tmp = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json_atomic(path: str | Path, obj) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


# --------------------------------------------------------------------------- helpers
def _require_file(path: Path, what: str = "file") -> Path:
    path = Path(path)
    if not path.exists():
        raise InputError(path, f"{what} does not exist")
    if path.is_dir():
        raise InputError(path, f"is a folder, expected a {what}")
    if path.stat().st_size == 0:
        raise InputError(path, f"{what} is empty")
    return path


def _header_says_metres(path: Path) -> bool:
    """True when the file's header (PLY/PCD comments, first 4 kB) declares ``units: m``."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    end = head.find(b"end_header")
    if end >= 0:
        head = head[:end]
    text = head.decode("latin-1").lower()
    for line in text.splitlines():
        s = line.replace("comment", "").replace("#", "").strip()
        if s.replace(" ", "") in ("units:m", "units=m", "unit:m", "unit=m", "unitsm"):
            return True
    return False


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


def _check_units(path: Path, points: np.ndarray):
    if _header_says_metres(path):
        raise InputError(path, "declares units of metres; batloc needs millimetres (scale by 1000)")
    extent = float(np.max(np.ptp(points, axis=0))) if len(points) > 1 else 0.0
    if len(points) > 1 and extent < MIN_EXTENT_MM:
        raise InputError(
            path,
            f"extent is only {extent:.4g} across: this looks like metres; batloc needs millimetres "
            "(scale the file by 1000)",
        )


def _check_ext(path: Path, allowed: tuple[str, ...], what: str):
    if path.suffix.lower() not in allowed:
        raise InputError(path, f"unsupported {what} format {path.suffix!r}; use one of {', '.join(allowed)}")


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


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
              "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
              "double": 8, "float64": 8}


def _ply_problem(path: Path) -> str | None:
    """Check a PLY body against its header: a truncated file is reported, never half-read."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(65536)
    end = head.find(b"end_header")
    if end < 0:
        return "no end_header in the PLY header"
    body_start = head.index(b"\n", end) + 1
    lines = head[:end].decode("latin-1").splitlines()
    fmt = next((l.split()[1] for l in lines if l.startswith("format")), "ascii")
    elements: list[list] = []  # [name, count, rowsize or None (lists)]
    for l in lines:
        parts = l.split()
        if parts[:1] == ["element"] and len(parts) == 3:
            elements.append([parts[1], int(parts[2]), 0])
        elif parts[:1] == ["property"] and elements:
            if parts[1] == "list":
                elements[-1][2] = None
            elif elements[-1][2] is not None:
                elements[-1][2] += _PLY_SIZES.get(parts[1], 0)
    if fmt == "ascii":
        with open(path, "rb") as f:
            f.seek(body_start)
            n_lines = sum(1 for line in f if line.strip())
        need = sum(e[1] for e in elements)
        return None if n_lines >= need else f"truncated: header declares {need} rows, file has {n_lines}"
    need = 0
    for name, count, rowsize in elements:
        if rowsize is None:  # variable-length rows (faces): at least one count byte each
            need += count
            continue
        need += count * rowsize
    have = size - body_start
    return None if have >= need else f"truncated: header needs at least {need} bytes of data, file has {have}"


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


def _looks_like(path: Path, ext: str) -> bool:
    with open(path, "rb") as f:
        head = f.read(64)
    if ext == ".ply":
        return head.startswith(b"ply")
    if ext == ".pcd":
        txt = head.lstrip()
        return txt.startswith(b"#") or txt.upper().startswith(b"VERSION") or txt.upper().startswith(b"FIELDS")
    return True


# --------------------------------------------------------------------------- clouds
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


# --------------------------------------------------------------------------- meshes
def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle mesh (``.stl``, ``.obj``, ``.ply`` with faces).

    Returns
    -------
    vertices : ndarray, shape (V, 3), mm
    triangles : ndarray, shape (F, 3), int
    """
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
    if ext in (".stl", ".obj"):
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
    raise InputError(path, f"unsupported reference format {path.suffix!r}; use .stl, .obj, .ply, .pcd or .xyz")


# --------------------------------------------------------------------------- support points
def read_points(path: str | Path) -> SupportPoints:
    """Read support points CSV: header ``id,x,y,z`` (+ optional ``nx,ny,nz``, ``path``), mm."""
    path = _require_file(Path(path), "support points CSV")
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except (UnicodeDecodeError, csv.Error) as e:
        raise InputError(path, f"not a readable CSV file: {e}") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise InputError(path, "support points CSV is empty")
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in ("id", "x", "y", "z") if c not in header]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)}; the header must start id,x,y,z")
    has_n = all(c in header for c in ("nx", "ny", "nz"))
    col = {c: header.index(c) for c in header}
    body = rows[1:]
    if not body:
        raise InputError(path, "has a header but no support points")
    ids, xyz, nrm, paths = [], [], [], []
    n_bad = 0
    for k, r in enumerate(body, start=2):
        if len(r) < len(header):
            raise InputError(path, f"line {k} has {len(r)} fields, the header has {len(header)}")
        try:
            p = [float(r[col[c]]) for c in ("x", "y", "z")]
            n = [float(r[col[c]]) for c in ("nx", "ny", "nz")] if has_n else None
        except ValueError:
            raise InputError(path, f"line {k}: coordinates are not numbers") from None
        if not np.all(np.isfinite(p)):
            n_bad += 1
            continue
        pid = r[col["id"]].strip()
        if not pid:
            raise InputError(path, f"line {k}: empty id")
        ids.append(pid)
        xyz.append(p)
        if has_n:
            nrm.append(n)
        if "path" in col:
            paths.append(r[col["path"]].strip())
    if not ids:
        raise InputError(path, "every support point has NaN or inf coordinates")
    if n_bad:
        log.warning("%s: dropped %d support points with NaN/inf coordinates", path, n_bad)
    seen, dups = set(), []
    for i in ids:
        if i in seen:
            dups.append(i)
        seen.add(i)
    if dups:
        raise InputError(path, f"duplicate support point id(s): {', '.join(sorted(set(dups))[:5])}")
    return SupportPoints(tuple(ids), np.array(xyz, dtype=float),
                         np.array(nrm, dtype=float) if has_n else None,
                         tuple(paths) if "path" in col else None)


def write_points(path: str | Path, pts: SupportPoints) -> None:
    """Write support points CSV atomically (normals and path columns where present)."""
    header = ["id", "x", "y", "z"]
    if pts.normals is not None:
        header += ["nx", "ny", "nz"]
    if pts.paths is not None:
        header += ["path"]
    lines = [",".join(header)]
    for i, pid in enumerate(pts.ids):
        row = [pid] + [f"{v:.6f}" for v in pts.xyz[i]]
        if pts.normals is not None:
            row += [f"{v:.6f}" for v in pts.normals[i]]
        if pts.paths is not None:
            row += [pts.paths[i]]
        lines.append(",".join(row))
    write_text_atomic(path, "\n".join(lines) + "\n")


# --------------------------------------------------------------------------- calibration
def _load_json(path: Path, what: str):
    path = _require_file(path, what)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"not valid JSON: {e}") from None


def read_calibration(path: str | Path) -> Calibration:
    """Read calibration JSON ``{"units": "mm", "camera_to_robot": 4x4, "object_to_camera": 4x4}``.

    Each matrix present must be rigid; ``units`` must be ``mm`` when given.
    """
    path = Path(path)
    d = _load_json(path, "calibration file")
    if not isinstance(d, dict):
        raise InputError(path, "calibration must be a JSON object")
    units = d.get("units", "mm")
    if units != "mm":
        raise InputError(path, f"units are {units!r}; batloc needs 'mm' (scale translations by 1000)")
    mats = {}
    for k in ("camera_to_robot", "object_to_camera"):
        if d.get(k) is not None:
            mats[k] = check_rigid(d[k], path, k)
    if not mats:
        raise InputError(path, "has neither camera_to_robot nor object_to_camera")
    extra = {k: v for k, v in d.items() if k not in ("units", "camera_to_robot", "object_to_camera")}
    return Calibration(mats.get("camera_to_robot"), mats.get("object_to_camera"), extra)


def write_calibration(path: str | Path, calib: Calibration, *, merge_into: str | Path | None = None) -> None:
    """Write calibration JSON atomically; with ``merge_into``, keys of that file not set here are kept."""
    out: dict = {"units": "mm"}
    if merge_into is not None:
        old = read_calibration(merge_into)
        out.update(old.extra)
        if old.camera_to_robot is not None:
            out["camera_to_robot"] = old.camera_to_robot
        if old.object_to_camera is not None:
            out["object_to_camera"] = old.object_to_camera
    out.update(calib.extra)
    if calib.camera_to_robot is not None:
        out["camera_to_robot"] = calib.camera_to_robot
    if calib.object_to_camera is not None:
        out["object_to_camera"] = calib.object_to_camera
    write_json_atomic(path, out)


# --------------------------------------------------------------------------- views
def _folder_index(folder: Path, index_name: str, what: str) -> tuple[Path, dict]:
    folder = Path(folder)
    if not folder.exists():
        raise InputError(folder, f"{what} folder does not exist")
    if not folder.is_dir():
        raise InputError(folder, f"is not a folder; expected a {what} folder with {index_name}")
    idx = folder / index_name
    if not idx.exists():
        raise InputError(idx, f"missing: a {what} folder needs {index_name}")
    d = _load_json(idx, index_name)
    if not isinstance(d, dict):
        raise InputError(idx, "must be a JSON object")
    return idx, d


def _files_list(idx: Path, d: dict, n_expected_key: str | None, n_expected: int | None) -> tuple[Path, ...]:
    files = d.get("files")
    if not isinstance(files, list) or not files:
        raise InputError(idx, "needs a non-empty 'files' list")
    if n_expected is not None and len(files) != n_expected:
        raise InputError(idx, f"'{n_expected_key}' has {n_expected} entries but 'files' has {len(files)}")
    out = []
    for f in files:
        p = idx.parent / str(f)
        if not p.exists():
            raise InputError(p, f"listed in {idx.name} but missing")
        out.append(p)
    return tuple(out)


def _angles(idx: Path, d: dict) -> tuple[float, ...]:
    a = d.get("angles_deg")
    if not isinstance(a, list) or not a:
        raise InputError(idx, "needs a non-empty 'angles_deg' list")
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise InputError(idx, "'angles_deg' must be numbers") from None
    if arr.ndim != 1 or not np.all(np.isfinite(arr)):
        raise InputError(idx, "'angles_deg' must be a flat list of finite numbers")
    return tuple(float(x) for x in arr)


def read_views(folder: str | Path) -> ViewSet:
    """Read a views folder's index (``views.json``); the captures are loaded on demand."""
    idx, d = _folder_index(Path(folder), "views.json", "views")
    angles = _angles(idx, d)
    files = _files_list(idx, d, "angles_deg", len(angles))
    return ViewSet(idx.parent, angles, files)


def write_views(folder: str | Path, views: list[tuple[float, Cloud]], *, prefix: str = "view") -> None:
    """Write a views folder: ``view_00.ply``... and ``views.json`` (written last)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i, (_, c) in enumerate(views):
        name = f"{prefix}_{i:02d}.ply"
        write_cloud(folder / name, c)
        names.append(name)
    write_json_atomic(folder / "views.json", {"angles_deg": [float(a) for a, _ in views], "files": names})


# --------------------------------------------------------------------------- calibration captures
def read_captures(folder: str | Path) -> CaptureSet:
    """Read a calibration captures folder's index (``captures.json``)."""
    idx, d = _folder_index(Path(folder), "captures.json", "calibration captures")
    b = d.get("board")
    try:
        cols, rows = (int(v) for v in b["inner_corners"])
        board = Board((cols, rows), float(b["square_mm"]), float(b.get("thickness_mm", 0.0)))
    except (TypeError, KeyError, ValueError):
        raise InputError(idx, "'board' must give inner_corners [cols, rows] and square_mm") from None
    if cols < 2 or rows < 2 or not board.square_mm > 0:
        raise InputError(idx, "board needs at least 2x2 inner corners and a positive square_mm")
    if board.square_mm < 1.0:
        raise InputError(idx, f"square_mm is {board.square_mm}: looks like metres; give millimetres")
    if "flange_to_robot" in d:
        poses = d["flange_to_robot"]
        if not isinstance(poses, list) or not poses:
            raise InputError(idx, "'flange_to_robot' must be a non-empty list of 4x4 matrices")
        mats = tuple(check_rigid(p, idx, f"flange_to_robot[{i}]") for i, p in enumerate(poses))
        files = _files_list(idx, d, "flange_to_robot", len(mats))
        return CaptureSet(idx.parent, board, files, flange_to_robot=mats)
    if "angles_deg" in d:
        angles = _angles(idx, d)
        files = _files_list(idx, d, "angles_deg", len(angles))
        return CaptureSet(idx.parent, board, files, angles_deg=angles)
    raise InputError(idx, "needs 'angles_deg' (turntable) or 'flange_to_robot' (eye-to-hand)")


def read_capture(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an organized capture ``.npz``: ``xyz`` (H, W, 3) float mm (NaN = no return), ``rgb`` (H, W, 3) uint8."""
    path = _require_file(Path(path), "capture")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "xyz" not in z or "rgb" not in z:
                raise InputError(path, f"capture needs arrays 'xyz' and 'rgb', has {sorted(z.files)}")
            xyz = np.asarray(z["xyz"], dtype=float)
            rgb = np.asarray(z["rgb"])
    except InputError:
        raise
    except Exception as e:  # numpy raises several types for corrupt archives
        raise InputError(path, f"not a readable .npz capture ({type(e).__name__})") from None
    if xyz.ndim != 3 or xyz.shape[2] != 3:
        raise InputError(path, f"'xyz' has shape {xyz.shape}, expected (H, W, 3)")
    if rgb.shape[:2] != xyz.shape[:2]:
        raise InputError(path, f"'rgb' shape {rgb.shape} does not match 'xyz' {xyz.shape}")
    if not np.any(np.isfinite(xyz).all(axis=2)):
        raise InputError(path, "capture has no valid 3D points")
    finite = xyz[np.isfinite(xyz).all(axis=2)]
    _check_units(path, finite)
    return xyz, rgb.astype(np.uint8)


def write_capture(path: str | Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, xyz=np.asarray(xyz, np.float32), rgb=np.asarray(rgb, np.uint8))


def write_captures(folder: str | Path, board: Board, captures: list[tuple[np.ndarray, np.ndarray]], *,
                   angles_deg=None, flange_to_robot=None) -> None:
    """Write a calibration captures folder (``capture_00.npz``..., then ``captures.json``)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i, (xyz, rgb) in enumerate(captures):
        name = f"capture_{i:02d}.npz"
        write_capture(folder / name, xyz, rgb)
        names.append(name)
    d = {"board": {"inner_corners": list(board.inner_corners), "square_mm": board.square_mm,
                   "thickness_mm": board.thickness_mm}, "files": names}
    if angles_deg is not None:
        d["angles_deg"] = [float(a) for a in angles_deg]
    if flange_to_robot is not None:
        d["flange_to_robot"] = [np.asarray(T).tolist() for T in flange_to_robot]
    write_json_atomic(folder / "captures.json", d)


# --------------------------------------------------------------------------- plain text matrices
def read_matrix_txt(path: str | Path, *, min_cols: int = 2) -> np.ndarray:
    """Read whitespace- (or comma-) separated numbers, one point a row (BCPD's ``.txt``)."""
    path = _require_file(Path(path), "point file")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise InputError(path, "not a text file of numbers") from None
    try:
        data = np.loadtxt(text.replace(",", " ").splitlines(), dtype=float, ndmin=2)
    except ValueError as e:
        raise InputError(path, f"not a table of numbers: {e}") from None
    if data.size == 0:
        raise InputError(path, "has no rows")
    if data.shape[1] < min_cols:
        raise InputError(path, f"has {data.shape[1]} column(s), expected at least {min_cols}")
    if not np.all(np.isfinite(data)):
        raise InputError(path, "contains NaN or inf")
    return data
