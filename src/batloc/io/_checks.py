"""Input checks the readers share: the file exists and is not empty, its suffix and header fit,
its body is not truncated, and its coordinates are millimetres."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import InputError

#: A cloud or mesh whose bounding box is smaller than this (mm) is taken to be in metres.
MIN_EXTENT_MM = 2.0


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
