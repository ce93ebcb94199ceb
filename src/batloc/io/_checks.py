"""Input checks the readers share: the file exists and is not empty, its suffix and header fit,
its body is not truncated, and its coordinates are millimetres."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ..errors import InputError

log = logging.getLogger(__package__)

#: A cloud, mesh or support points file whose bounding box is smaller than this (mm) is taken to be
#: in metres (a module is tens to hundreds of mm across; in metres its numbers are below ~2).
MIN_EXTENT_MM = 2.0

#: A calibration or flange translation shorter than this (mm) is taken to be in metres. No real cell
#: has a camera within 20 mm of its table axis (object_to_camera) or of the robot base origin
#: (camera_to_robot), nor a flange within 20 mm of the base origin; in metres the same numbers are
#: below ~5. An exactly zero translation is a declared identity frame and passes.
MIN_TRANSLATION_MM = 20.0

#: object_to_camera shorter than this (mm) is warned about: no structured-light camera works closer
#: than ~150 mm to what it scans (the closest-range ones start near 160 mm).
MIN_CAMERA_TABLE_MM = 150.0

#: camera_to_robot shorter than this (mm) is warned about: the robot base origin lies inside the
#: robot's base, so a camera this close to it is almost certainly a wrong calibration.
MIN_CAMERA_ROBOT_MM = 100.0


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


def _metres_problem(what: str, size: float, scale: str = "the file") -> str:
    """The one-line problem for numbers that read as metres: ``what`` is only ``size``."""
    return (f"{what} is only {size:.4g}: this looks like metres; batloc needs millimetres "
            f"(scale {scale} by 1000)")


def _check_translation(path: Path | None, name: str, T: np.ndarray, warn_below: float, why: str) -> None:
    """Refuse a rigid transform's translation that reads as metres; warn about an implausibly short one.

    Parameters
    ----------
    path : Path or None
        The file at fault (leads the message).
    name : str
        The matrix's key (``camera_to_robot``...).
    T : ndarray, shape (4, 4)
        Rigid transform, translation in mm.
    warn_below : float
        Translations shorter than this (mm), yet not metres, are logged as a warning.
    why : str
        What the translation is, for the warning.
    """
    d = float(np.linalg.norm(np.asarray(T, dtype=float)[:3, 3]))
    if d == 0.0:
        return
    if d < MIN_TRANSLATION_MM:
        raise InputError(path, _metres_problem(f"the translation of {name}", d, "translations"))
    if d < warn_below:
        log.warning("%s: %s is only %.1f mm; %s", path, name, d, why)


def check_flange_units(path: Path | None, poses) -> None:
    """Refuse flange poses (K, 4, 4) whose translations all read as metres (every one under
    :data:`MIN_TRANSLATION_MM` from the robot base origin)."""
    t = np.linalg.norm(np.asarray(poses, dtype=float)[:, :3, 3], axis=1)
    if len(t) and float(t.max()) < MIN_TRANSLATION_MM:
        raise InputError(path, _metres_problem("the largest flange_to_robot translation", float(t.max()),
                                               "translations"))


def _check_units(path: Path, points: np.ndarray):
    if _header_says_metres(path):
        raise InputError(path, "declares units of metres; batloc needs millimetres (scale by 1000)")
    extent = float(np.max(np.ptp(points, axis=0))) if len(points) > 1 else 0.0
    if len(points) > 1 and extent < MIN_EXTENT_MM:
        raise InputError(path, _metres_problem("extent", extent).replace(": this", " across: this"))


def _check_ext(path: Path, allowed: tuple[str, ...], what: str):
    if path.suffix.lower() not in allowed:
        raise InputError(path, f"unsupported {what} format {path.suffix!r}; use one of {', '.join(allowed)}")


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
    for _name, count, rowsize in elements:
        if rowsize is None:  # variable-length rows (faces): at least one count byte each
            need += count
            continue
        need += count * rowsize
    have = size - body_start
    return None if have >= need else f"truncated: header needs at least {need} bytes of data, file has {have}"


def _looks_like(path: Path, ext: str) -> bool:
    with open(path, "rb") as f:
        head = f.read(64)
    if ext == ".ply":
        return head.startswith(b"ply")
    if ext == ".pcd":
        txt = head.lstrip()
        return txt.startswith(b"#") or txt.upper().startswith(b"VERSION") or txt.upper().startswith(b"FIELDS")
    return True


def _load_json(path: Path, what: str):
    path = _require_file(path, what)
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"not valid JSON: {e}") from None
