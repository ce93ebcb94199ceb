"""Calibration JSON files (``camera_to_robot``, ``object_to_camera``, mm)."""
from __future__ import annotations

from pathlib import Path

from ..errors import InputError
from ..transforms import check_rigid
from ..types import Calibration
from ._atomic import write_json_atomic
from ._checks import MIN_CAMERA_ROBOT_MM, MIN_CAMERA_TABLE_MM, _check_translation, _load_json

__all__ = ["read_calibration", "write_calibration"]


def read_calibration(path: str | Path) -> Calibration:
    """Read calibration JSON ``{"units": "mm", "camera_to_robot": 4x4, "object_to_camera": 4x4}``.

    Each matrix present must be rigid; ``units`` must be ``mm`` when given. A translation under
    :data:`~batloc.io._checks.MIN_TRANSLATION_MM` (20 mm) but not zero is refused as metres; an
    ``object_to_camera`` under 150 mm or a ``camera_to_robot`` under 100 mm is logged as a warning.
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
    if "object_to_camera" in mats:
        _check_translation(path, "object_to_camera", mats["object_to_camera"], MIN_CAMERA_TABLE_MM,
                           f"no structured-light camera works this close to the table axis "
                           f"(expected at least {MIN_CAMERA_TABLE_MM:.0f} mm)")
    if "camera_to_robot" in mats:
        _check_translation(path, "camera_to_robot", mats["camera_to_robot"], MIN_CAMERA_ROBOT_MM,
                           f"a camera this close to the robot base origin is implausible "
                           f"(expected at least {MIN_CAMERA_ROBOT_MM:.0f} mm)")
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
