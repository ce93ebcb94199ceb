"""Folders with an index file: turntable views (``views.json``) and calibration captures
(``captures.json`` and organized ``.npz`` captures)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from ..transforms import check_rigid
from ..types import Board, CaptureSet, Cloud, ViewSet
from ._atomic import atomic_path, write_json_atomic
from ._checks import _check_units, _load_json, _require_file, check_flange_units
from ._clouds import write_cloud

__all__ = ["read_views", "write_views", "read_captures", "read_capture", "write_capture", "write_captures"]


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
        check_flange_units(idx, mats)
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
