"""Compare a localization with the digital twin's truth (``truth.csv``)."""
from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .result import LocalizationResult

__all__ = ["Truth", "read_truth", "PointErrors", "point_errors"]

_FRAMES = ("robot", "camera", "object")


@dataclass(frozen=True)
class Truth:
    """True support-point coordinates per frame (mm); rows follow ``ids``."""

    ids: tuple[str, ...]
    frames: dict


def read_truth(path: str | Path) -> Truth:
    """Read ``truth.csv`` (``id,robot_x,...,object_z``)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "truth file does not exist")
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise InputError(path, "truth file is empty")
    frames = {}
    for fr in _FRAMES:
        cols = [f"{fr}_{c}" for c in "xyz"]
        if all(c in rows[0] for c in cols):
            frames[fr] = np.array([[float(r[c]) for c in cols] for r in rows])
    return Truth(tuple(r["id"] for r in rows), frames)


@dataclass(frozen=True)
class PointErrors:
    """Per-point Euclidean errors (mm) in one frame, with summary statistics."""

    frame: str
    ids: tuple[str, ...]
    errors_mm: np.ndarray

    @property
    def median(self) -> float:
        return float(np.median(self.errors_mm))

    @property
    def p95(self) -> float:
        return float(np.percentile(self.errors_mm, 95))

    @property
    def max(self) -> float:
        return float(np.max(self.errors_mm))

    def summary(self) -> dict:
        return {"frame": self.frame, "n": len(self.ids), "median_mm": self.median, "p95_mm": self.p95,
                "max_mm": self.max}


def point_errors(result: LocalizationResult, truth: Truth, frame: str = "camera", *,
                 estimated: bool = False) -> PointErrors:
    """Errors of the result's points against the truth, matched by id, in ``frame``.

    ``estimated``: of the estimates a rejected result withholds (``extras["points_estimated"]``),
    for diagnosing a rejection; never what a robot is given."""
    pts = result.extras.get("points_estimated", result.points) if estimated else result.points
    est = getattr(pts, frame)
    if est is None or frame not in truth.frames:
        raise ValueError(f"frame {frame!r} missing in the result or the truth")
    index = {pid: i for i, pid in enumerate(truth.ids)}
    rows = [index[p] for p in result.points.ids]
    err = np.linalg.norm(est - truth.frames[frame][rows], axis=1)
    return PointErrors(frame, result.points.ids, err)
