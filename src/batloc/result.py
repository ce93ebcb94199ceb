"""The localization result: one frozen object, written as the contract's result JSON."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .io import write_json_atomic, write_text_atomic

__all__ = ["SCHEMA", "LocalizedPoints", "LocalizedPath", "LocalizationResult", "write_result", "write_result_csv"]

SCHEMA = "batloc.localization/2"
TIMING_KEYS = ("preprocessing", "merging", "coarse_registration", "fine_registration", "total")


@dataclass(frozen=True)
class LocalizedPoints:
    """Support points in every frame the calibration gives (mm); rows follow ``ids``.

    ``object`` and ``robot`` (and their normals) are None without the matching calibration;
    ``camera``/``object``/``robot`` and their normals are None in a rejected result.

    Attributes
    ----------
    ids : tuple of str, length K
    reference : ndarray, shape (K, 3)
    camera, object, robot : ndarray, shape (K, 3) or None
    sigma_mm : ndarray, shape (K,)
        1-sigma per coordinate, mm.
    status : tuple of str
        ``ok``, ``uncertain`` or ``unseen`` per point (a robot mills only ``ok`` points).
    reasons : tuple of tuple of str
        Why each point is not ``ok``.
    normal_camera, normal_object, normal_robot : ndarray, shape (K, 3) or None
        Outward unit normal of the deformed surface at each point.
    paths : tuple of str or None
        Milling path name per point ('' where none), from the points file.
    """

    ids: tuple[str, ...]
    reference: np.ndarray
    camera: np.ndarray | None
    sigma_mm: np.ndarray
    object: np.ndarray | None = None
    robot: np.ndarray | None = None
    status: tuple[str, ...] = ()
    reasons: tuple[tuple[str, ...], ...] = ()
    normal_camera: np.ndarray | None = None
    normal_object: np.ndarray | None = None
    normal_robot: np.ndarray | None = None
    paths: tuple[str, ...] | None = None

    @property
    def ok(self) -> np.ndarray:
        """Boolean mask (K,) of the ``ok`` points."""
        return np.array([s == "ok" for s in self.status], bool)

    def withheld(self) -> LocalizedPoints:
        """The same points with every camera/object/robot coordinate and normal removed."""
        return LocalizedPoints(self.ids, self.reference, None, self.sigma_mm, None, None, self.status, self.reasons,
                               paths=self.paths)


@dataclass(frozen=True)
class LocalizedPath:
    """One milling path followed on the deformed surface (mm); samples in path order.

    Samples run from the path's first support point to its last through every support point in
    the points file's order, no more than ``max_spacing_mm`` (1 mm) apart in the robot frame
    (see ``docs/engagement.md``). Coordinates and normals are None in a rejected result and where
    the calibration lacks the frame.

    Attributes
    ----------
    name : str
    ids : tuple of str, length V
        The path's support points, in order.
    vertices : ndarray of int, shape (V,)
        Index of each support point among the samples (the first is 0, the last S - 1).
    reference : ndarray, shape (S, 3)
        Each sample on the reference surface (reference frame).
    camera, object, robot : ndarray, shape (S, 3) or None
    normal_camera, normal_object, normal_robot : ndarray, shape (S, 3) or None
        Outward unit normal of the deformed surface at each sample.
    sigma_mm : ndarray, shape (S,)
        1-sigma per coordinate, combined like the support points'.
    status : tuple of str, length S
        ``ok``, ``uncertain`` or ``unseen`` per sample, by the support points' gates.
    flags : tuple of str
        One sentence per problem along the path (unseen or uncertain stretches, gaps over the
        spacing); empty when every sample is ``ok``.
    """

    name: str
    ids: tuple[str, ...]
    vertices: np.ndarray
    reference: np.ndarray
    camera: np.ndarray | None
    sigma_mm: np.ndarray
    status: tuple[str, ...]
    flags: tuple[str, ...] = ()
    object: np.ndarray | None = None
    robot: np.ndarray | None = None
    normal_camera: np.ndarray | None = None
    normal_object: np.ndarray | None = None
    normal_robot: np.ndarray | None = None

    @property
    def ok(self) -> np.ndarray:
        """Boolean mask (S,) of the ``ok`` samples."""
        return np.array([s == "ok" for s in self.status], bool)

    def withheld(self) -> LocalizedPath:
        """The same path with every camera/object/robot coordinate and normal removed."""
        return LocalizedPath(self.name, self.ids, self.vertices, self.reference, None, self.sigma_mm, self.status,
                             self.flags)

    def to_dict(self) -> dict:
        """The contract's ``paths`` entry (frames only where given)."""
        d: dict = {"name": self.name, "ids": list(self.ids), "vertices": [int(v) for v in self.vertices],
                   "reference": np.round(self.reference, 4).tolist()}
        if self.camera is not None:
            for frame in ("camera", "object", "robot"):
                a = getattr(self, frame)
                if a is not None:
                    d[frame] = np.round(a, 4).tolist()
            for frame in ("camera", "object", "robot"):
                a = getattr(self, f"normal_{frame}")
                if a is not None:
                    d[f"normal_{frame}"] = np.round(a, 6).tolist()
        d["sigma_mm"] = np.round(self.sigma_mm, 4).tolist()
        d["status"] = list(self.status)
        d["flags"] = list(self.flags)
        return d


@dataclass(frozen=True)
class LocalizationResult:
    """What :func:`batloc.localize` returns.

    Attributes
    ----------
    status : {"ok", "partial", "rejected"}
        ``partial``: the module is localized but some points are not ``ok``.
    reasons : tuple of str
        Module level: one sentence per tripped module gate, or why points are withheld.
    preset : str or None
    points : LocalizedPoints
        A rejected result carries no camera/object/robot coordinates, as the contract says.
    placement : Placement or None
        How the module stood (reference up, stack axis, found or given).
    reference_to_camera : ndarray, shape (4, 4)
        The rigid (coarse) registration.
    quality : dict
        Gate inputs and per-gate checks.
    timings_s : dict
        preprocessing, merging, coarse_registration, fine_registration, total (s, compute only).
    parameters : dict
        The effective configuration.
    table_angle_deg : float
    paths : tuple of LocalizedPath
        Every milling path of two or more support points (no coordinates when rejected).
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
    placement: object = None
    paths: tuple = ()
    extras: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def ok(self) -> bool:
        """Every point is ``ok``."""
        return self.status == "ok"

    @property
    def localized(self) -> bool:
        """The module is localized (``ok`` or ``partial``): coordinates are given."""
        return self.status in ("ok", "partial")

    @property
    def exit_code(self) -> int:
        """The contract's exit code: 0 ok, 4 partial, 3 rejected."""
        return {"ok": 0, "partial": 4}.get(self.status, 3)

    def to_dict(self) -> dict:
        pts = []
        P = self.points
        for i, pid in enumerate(P.ids):
            d = {"id": pid, "status": P.status[i] if P.status else ("ok" if self.ok else "unseen"),
                 "reasons": list(P.reasons[i]) if P.reasons else []}
            if P.paths is not None and P.paths[i]:
                d["path"] = P.paths[i]
            d["reference"] = P.reference[i].tolist()
            if self.localized and P.camera is not None:
                for frame in ("camera", "object", "robot"):
                    a = getattr(P, frame)
                    if a is not None:
                        d[frame] = a[i].tolist()
                for frame in ("camera", "object", "robot"):
                    a = getattr(P, f"normal_{frame}")
                    if a is not None:
                        d[f"normal_{frame}"] = a[i].tolist()
            d["sigma_mm"] = float(P.sigma_mm[i])
            pts.append(d)
        return {
            "schema": SCHEMA,
            "status": self.status,
            "reasons": list(self.reasons),
            "preset": self.preset,
            "placement": None if self.placement is None else self.placement.to_dict(),
            "table_angle_deg": float(self.table_angle_deg),
            "points": pts,
            **({"paths": [p.to_dict() for p in self.paths]} if self.paths else {}),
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
    """Write ``id,robot_x..z,camera_x..z,object_x..z,normal_robot_x..z,...,sigma_mm,status`` (frames
    present only; no coordinates if rejected)."""
    P = result.points
    frames = []
    if result.localized and P.camera is not None:
        frames = [(n, a) for n, a in (("robot", P.robot), ("camera", P.camera), ("object", P.object),
                                      ("normal_robot", P.normal_robot), ("normal_camera", P.normal_camera),
                                      ("normal_object", P.normal_object)) if a is not None]
    header = ["id"] + [f"{n}_{c}" for n, _ in frames for c in "xyz"] + ["sigma_mm", "status"]
    lines = [",".join(header)]
    for i, pid in enumerate(P.ids):
        st = P.status[i] if P.status else ("ok" if result.ok else "unseen")
        row = [pid] + [f"{v:.4f}" for _, a in frames for v in a[i]] + [f"{P.sigma_mm[i]:.4f}", st]
        lines.append(",".join(row))
    write_text_atomic(path, "\n".join(lines) + "\n")
