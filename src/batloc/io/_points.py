"""Support points CSV files, and plain text tables of points (BCPD's ``.txt``), mm."""
from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..types import SupportPoints
from ._atomic import write_text_atomic
from ._checks import MIN_EXTENT_MM, _check_units, _metres_problem, _require_file

log = logging.getLogger(__package__)

__all__ = ["read_points", "write_points", "read_matrix_txt"]


def read_points(path: str | Path) -> SupportPoints:
    """Read support points CSV: header ``id,x,y,z`` (+ optional ``nx,ny,nz``, ``path``), mm.

    Points in metres are refused (see :func:`_check_points_units`)."""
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
    _check_points_units(path, np.array(xyz, dtype=float))
    return SupportPoints(tuple(ids), np.array(xyz, dtype=float),
                         np.array(nrm, dtype=float) if has_n else None,
                         tuple(paths) if "path" in col else None)


def _check_points_units(path: Path, xyz: np.ndarray) -> None:
    """Refuse support points in metres: several points spanning under :data:`MIN_EXTENT_MM`, or a
    single point under :data:`MIN_EXTENT_MM` from the origin (yet not at it)."""
    if len(xyz) > 1:
        _check_units(path, xyz)
        return
    r = float(np.abs(xyz).max())
    if 0.0 < r < MIN_EXTENT_MM:
        raise InputError(path, _metres_problem("the only support point's largest coordinate", r))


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
