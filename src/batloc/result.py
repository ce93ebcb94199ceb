"""The localization result: one frozen object, written as the contract's result JSON."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import write_json_atomic, write_text_atomic

__all__ = ["SCHEMA", "LocalizedPoints", "LocalizationResult", "write_result", "write_result_csv"]

SCHEMA = "batloc.localization/1"
TIMING_KEYS = ("preprocessing", "merging", "coarse_registration", "fine_registration", "total")


@dataclass(frozen=True)
class LocalizedPoints:
    """Support points in every frame the calibration gives (mm); rows follow ``ids``.

    ``object`` and ``robot`` are None without the matching calibration.
    """

    ids: tuple[str, ...]
    reference: np.ndarray
    camera: np.ndarray
    sigma_mm: np.ndarray
    object: np.ndarray | None = None
    robot: np.ndarray | None = None


@dataclass(frozen=True)
class LocalizationResult:
    """What :func:`batloc.localize` returns.

    Attributes
    ----------
    status : {"ok", "rejected"}
    reasons : tuple of str
        One sentence per tripped quality gate (empty when ok).
    preset : str or None
    points : LocalizedPoints
        Always computed; :meth:`to_dict` leaves the camera/object/robot coordinates out of a
        rejected result, as the contract says.
    reference_to_camera : ndarray, shape (4, 4)
        The rigid (coarse) registration.
    quality : dict
        Gate inputs and per-gate checks.
    timings_s : dict
        preprocessing, merging, coarse_registration, fine_registration, total (s, compute only).
    parameters : dict
        The effective configuration.
    table_angle_deg : float
    """

    status: str
    reasons: tuple[str, ...]
    preset: str | None
    points: LocalizedPoints
    reference_to_camera: np.ndarray
    quality: dict
    timings_s: dict
    parameters: dict
    table_angle_deg: float = 0.0
    extras: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def to_dict(self) -> dict:
        pts = []
        P = self.points
        for i, pid in enumerate(P.ids):
            d = {"id": pid, "reference": P.reference[i].tolist()}
            if self.ok:
                d["camera"] = P.camera[i].tolist()
                if P.object is not None:
                    d["object"] = P.object[i].tolist()
                if P.robot is not None:
                    d["robot"] = P.robot[i].tolist()
            d["sigma_mm"] = float(P.sigma_mm[i])
            pts.append(d)
        return {
            "schema": SCHEMA,
            "status": self.status,
            "reasons": list(self.reasons),
            "preset": self.preset,
            "table_angle_deg": float(self.table_angle_deg),
            "points": pts,
            "reference_to_camera": np.asarray(self.reference_to_camera).tolist(),
            "quality": self.quality,
            "timings_s": {k: float(self.timings_s.get(k, 0.0)) for k in TIMING_KEYS}
            | {k: float(v) for k, v in self.timings_s.items() if k not in TIMING_KEYS},
            "parameters": self.parameters,
        }


def write_result(path: str | Path, result: LocalizationResult) -> None:
    """Write the result JSON atomically."""
    write_json_atomic(path, result.to_dict())


def write_result_csv(path: str | Path, result: LocalizationResult) -> None:
    """Write ``id,robot_x..z,camera_x..z,object_x..z,sigma_mm`` (frames present only; none if rejected)."""
    P = result.points
    frames = []
    if result.ok:
        frames = [(n, a) for n, a in (("robot", P.robot), ("camera", P.camera), ("object", P.object)) if a is not None]
    header = ["id"] + [f"{n}_{c}" for n, _ in frames for c in "xyz"] + ["sigma_mm"]
    lines = [",".join(header)]
    for i, pid in enumerate(P.ids):
        row = [pid] + [f"{v:.4f}" for _, a in frames for v in a[i]] + [f"{P.sigma_mm[i]:.4f}"]
        lines.append(",".join(row))
    write_text_atomic(path, "\n".join(lines) + "\n")
