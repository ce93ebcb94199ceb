"""Camera and turntable adapters: what drives a cell's hardware into a views folder or a service job.

- :class:`Camera`: ``capture()`` returns one capture in the camera frame (mm).
- :class:`Turntable`: ``move_to(angle_deg)`` turns the table (right-hand about object +z) and
  returns when it stands, with the angle it reached.
- :func:`acquire_views` turns and captures at each angle, yielding ``(angle_deg, Cloud)`` as each
  view lands (so a caller can hand it on, e.g. ``PUT /v1/jobs/{id}/views/{angle}``, while the
  table moves on).

Implementations: :class:`ReplayCamera` (a views folder, for tests and dry runs),
:class:`SimCamera` (the digital twin, :func:`batloc.sim.simulate_case`), :class:`ZividCamera`
(a Zivid 2/2+ camera through the vendor's SDK: the optional extra ``zivid``), and the tables
:class:`VirtualTurntable` (for replay and the twin: it only records the angle) and
:class:`ManualTurntable` (asks the operator to turn the table).
"""
from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import InputError
from ..io import Cloud

__all__ = ["Camera", "Turntable", "VirtualTurntable", "ManualTurntable", "ReplayCamera", "SimCamera",
           "ZividCamera", "acquire_views", "open_devices", "default_angles"]


@runtime_checkable
class Camera(Protocol):
    """A 3D camera: one capture per call, points (N, 3) in mm in its optical frame (z forward)."""

    def capture(self) -> Cloud: ...

    def close(self) -> None: ...


@runtime_checkable
class Turntable(Protocol):
    """A turntable: ``move_to`` blocks until the table stands at ``angle_deg`` and returns the
    angle it reached (degrees, right-hand about object +z)."""

    def move_to(self, angle_deg: float) -> float: ...

    def close(self) -> None: ...


def default_angles(n_views: int = 8) -> list[float]:
    """``n_views`` angles evenly around the table, from 0 (degrees)."""
    if n_views < 1:
        raise InputError(None, f"the number of views must be at least 1, not {n_views}")
    return [float(a) for a in np.arange(n_views) * 360.0 / n_views]


def _same_angle(a: float, b: float, tol: float = 1e-6) -> bool:
    d = (a - b) % 360.0
    return min(d, 360.0 - d) <= tol


class VirtualTurntable:
    """A table that only records where it was told to go (replay and the twin need no motor)."""

    def __init__(self):
        self.angle_deg = 0.0

    def move_to(self, angle_deg: float) -> float:
        self.angle_deg = float(angle_deg)
        return self.angle_deg

    def close(self) -> None:
        pass


class ManualTurntable:
    """The operator turns the table: ``ask(message)`` must return once it stands at the angle
    (the CLI asks on the terminal; a cell's HMI can pass its own)."""

    def __init__(self, ask: Callable[[str], None]):
        self._ask = ask
        self.angle_deg = 0.0

    def move_to(self, angle_deg: float) -> float:
        self._ask(f"turn the table to {float(angle_deg):g} deg, then confirm")
        self.angle_deg = float(angle_deg)
        return self.angle_deg

    def close(self) -> None:
        pass


class _ViewsByAngle:
    """Captures that exist already, looked up by the table's current angle."""

    def __init__(self, views: Sequence[tuple[float, Callable[[], Cloud]]], table: VirtualTurntable, source: str):
        self._views = list(views)
        self.table = table
        self._source = source

    @property
    def angles_deg(self) -> list[float]:
        return [a for a, _ in self._views]

    def capture(self) -> Cloud:
        for a, load in self._views:
            if _same_angle(a, self.table.angle_deg):
                return load()
        raise InputError(None, f"{self._source} has no capture at table angle {self.table.angle_deg:g} deg "
                         f"(it has {', '.join(f'{a:g}' for a in self.angles_deg)})")

    def close(self) -> None:
        pass


class ReplayCamera(_ViewsByAngle):
    """Replays a views folder (``views.json`` + captures): ``capture()`` returns the view taken at
    the table's current angle.

    Parameters
    ----------
    views_dir : path
        A views folder (``../shared/SPEC.md``, "Files").
    table : VirtualTurntable, optional
        The table whose angle selects the view (a new one by default; see ``.table``).
    """

    def __init__(self, views_dir: str | Path, table: VirtualTurntable | None = None):
        from ..io import read_views

        vs = read_views(views_dir)
        super().__init__([(a, (lambda i=i: vs.load(i))) for i, a in enumerate(vs.angles_deg)],
                         table or VirtualTurntable(), f"views folder {views_dir}")


class SimCamera(_ViewsByAngle):
    """The digital twin's camera: the captures of :func:`batloc.sim.simulate_case` (ray-cast
    structured light with noise, dropout and flying pixels), by table angle.

    Parameters
    ----------
    seed : int
    stride : int
        Camera pixel stride (1 = full 1944 x 1200 resolution; 8 is quick).
    kind : {"pouch", "prismatic"} or None
    table : VirtualTurntable, optional

    Attributes
    ----------
    case : batloc.sim.SimCase
        The whole simulated case (its calibration, reference and truth).
    """

    def __init__(self, seed: int = 0, stride: int = 4, kind: str | None = None, table: VirtualTurntable | None = None):
        from ..sim import SimConfig, simulate_case

        self.case = simulate_case(seed, None, SimConfig(stride=stride, calibration_captures=False), kind=kind)
        super().__init__([(a, (lambda c=c: c)) for a, c in self.case.views], table or VirtualTurntable(),
                         f"the simulated case (seed {seed})")


class ZividCamera:
    """A Zivid 2/2+ structured-light camera through the Zivid SDK's Python package (extra ``zivid``;
    the SDK itself comes from zivid.com and cannot be installed from PyPI alone).

    The SDK calls, in order (SDK 2.x):

    - ``zivid.Application()`` once per process, then ``app.connect_camera()`` (the first camera
      found) or ``app.connect_camera(serial_number=...)``;
    - settings: ``zivid.Settings.load(path)`` (a ``.yml`` exported from Zivid Studio) or
      ``zivid.Settings(acquisitions=[zivid.Settings.Acquisition()])``;
    - per view: ``frame = camera.capture(settings)`` (``capture_3d`` on SDK >= 2.12),
      ``xyz = frame.point_cloud().copy_data("xyz")``, an (H, W, 3) float32 array in mm in the
      camera's optical frame with NaN where there was no return, and
      ``copy_data("rgba")`` for colour;
    - ``camera.disconnect()`` on close.

    Raises
    ------
    InputError
        When the ``zivid`` package is not installed (or no camera answers).
    """

    def __init__(self, settings_path: str | Path | None = None, serial_number: str | None = None):
        try:
            import zivid  # noqa: F401
        except ImportError:
            raise InputError(None, "the Zivid camera needs the Zivid SDK (zivid.com) and its Python package: "
                             "pip install 'batloc[zivid]'") from None
        self._zivid = zivid
        self._app = zivid.Application()
        try:
            self._camera = (self._app.connect_camera(serial_number=serial_number) if serial_number
                            else self._app.connect_camera())
        except RuntimeError as e:
            raise InputError(None, f"no Zivid camera could be connected: {e}") from None
        if settings_path is not None:
            self._settings = zivid.Settings.load(str(settings_path))
        else:
            self._settings = zivid.Settings(acquisitions=[zivid.Settings.Acquisition()])

    def capture(self) -> Cloud:
        cam = self._camera
        frame = cam.capture_3d(self._settings) if hasattr(cam, "capture_3d") else cam.capture(self._settings)
        pc = frame.point_cloud()
        xyz = np.asarray(pc.copy_data("xyz"), dtype=np.float64).reshape(-1, 3)
        rgba = np.asarray(pc.copy_data("rgba")).reshape(-1, 4)
        ok = np.isfinite(xyz).all(axis=1)
        return Cloud(np.ascontiguousarray(xyz[ok]), None, rgba[ok, :3].astype(np.float64) / 255.0)

    def close(self) -> None:
        self._camera.disconnect()


def acquire_views(camera: Camera, table: Turntable, angles_deg: Sequence[float]) -> Iterator[tuple[float, Cloud]]:
    """Turn and capture at each angle; yields ``(angle_reached_deg, Cloud)`` as each view lands."""
    for a in angles_deg:
        if not math.isfinite(float(a)):
            raise InputError(None, f"table angle {a!r} is not finite")
        reached = table.move_to(float(a))
        cloud = camera.capture()
        if len(cloud) == 0:
            raise InputError(None, f"the capture at table angle {reached:g} deg has no points")
        yield float(reached), cloud


def open_devices(spec: str, *, seed: int = 0, stride: int = 4, zivid_settings: str | Path | None = None,
                 ask: Callable[[str], None] | None = None) -> tuple[Camera, Turntable, list[float] | None]:
    """A camera and a table from ``replay:DIR``, ``sim`` or ``zivid``.

    Returns ``(camera, table, angles)``; ``angles`` are the ones the source has (replay, twin),
    or None where any may be asked for (a real camera).
    """
    kind, _, arg = spec.partition(":")
    if kind == "replay":
        if not arg:
            raise InputError(None, "--camera replay needs a views folder: replay:DIR")
        cam = ReplayCamera(arg)
        return cam, cam.table, cam.angles_deg
    if kind == "sim":
        cam = SimCamera(seed=seed, stride=stride)
        return cam, cam.table, cam.angles_deg
    if kind == "zivid":
        if ask is None:
            raise InputError(None, "a Zivid camera needs a turntable: none is configured (the operator is asked "
                             "to turn it in a terminal)")
        return ZividCamera(zivid_settings, arg or None), ManualTurntable(ask), None
    raise InputError(None, f"unknown camera {spec!r}; use replay:DIR, sim or zivid")
