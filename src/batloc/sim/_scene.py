"""The disassembly cell around the module: turntable top, clamp posts, how the module stands
(:class:`Stand`), its placement on the table, the fixed camera (object_to_camera) and the robot
base (camera_to_robot).

Object frame (docs/conventions.md): origin on the turntable axis in the table-top plane, +z up,
+x the horizontal projection of the direction from the axis toward the camera centre at angle 0.
Stand frame: the object frame before the placement's yaw and offset (the module's footprint
centred on the axis, canonical +x along stand +x).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..transforms import apply, make_transform, rot_z, rotation_about, unit
from ._config import ModuleSpec, SimConfig
from ._mesh import cylinder

__all__ = ["Cell", "Stand", "make_stand", "draw_cell", "working_distance", "table_mesh", "clamp_mesh"]


@dataclass(frozen=True)
class Stand:
    """How the module stands before its placement on the table (mm).

    Attributes
    ----------
    canonical_to_stand : (4, 4), the canonical CAD frame to the stand frame: the module resting on
        its bottom end plate (vertical) or on its -y side face (horizontal, stack axis along -y)
        at height ``base_mm``, footprint centred on the axis
    base_mm : float, height of the face it rests on (the base block's top; 0: the table)
    height_mm : float, the undeformed module's vertical extent
    orientation : str
    """

    canonical_to_stand: np.ndarray
    base_mm: float
    height_mm: float
    orientation: str

    @property
    def is_identity(self) -> bool:
        return bool(np.array_equal(self.canonical_to_stand, np.eye(4)))


def make_stand(spec: ModuleSpec, config: SimConfig, vertices: np.ndarray, base_mm: float = 0.0) -> Stand:
    """The :class:`Stand` of ``spec`` (CAD ``vertices`` (n, 3), canonical frame) under ``config.orientation``."""
    if config.orientation == "vertical":
        T = make_transform(np.eye(3), [0.0, 0.0, base_mm]) if base_mm else np.eye(4)
        return Stand(T, float(base_mm), spec.height_mm, "vertical")
    # canonical (x, y, z) -> (x, -z, y): +y up, stack along -y
    R = rotation_about([1, 0, 0], np.radians(90.0)).round(12)
    y_min, y_max = float(vertices[:, 1].min()), float(vertices[:, 1].max())
    T = make_transform(R, [0.0, spec.height_mm / 2, base_mm - y_min])
    return Stand(T, float(base_mm), y_max - y_min, "horizontal")


@dataclass(frozen=True)
class Cell:
    """True geometry of the cell (all 4x4, mm).

    Attributes
    ----------
    canonical_to_object : the module's placement on the table (the canonical CAD frame to the
        object frame: its stand, then yaw about z and offset from the axis)
    stand_to_object : the placement alone (yaw about z, offset from the axis)
    object_to_camera : the fixed camera seeing the table at angle 0
    camera_to_robot : the camera in the robot base frame
    yaw_deg, offset_mm : the placement's yaw and horizontal offset (2,) from the axis
    elevation_deg : camera elevation above the table plane
    working_distance_mm : camera centre to the module's centre
    """

    canonical_to_object: np.ndarray
    stand_to_object: np.ndarray
    object_to_camera: np.ndarray
    camera_to_robot: np.ndarray
    yaw_deg: float
    offset_mm: np.ndarray
    elevation_deg: float
    working_distance_mm: float


def working_distance(height_mm: float, config: SimConfig, footprint_mm: float = 0.0) -> float:
    """Camera centre to module centre (mm): ``working_distance_mm``, farther for a module too tall
    to leave the table around the axis in view (top above the table > ``max_height_fraction`` of
    the distance), or too long (``footprint_mm``, its horizontal diagonal, > 1.6 x that)."""
    return float(max(config.working_distance_mm, height_mm / config.max_height_fraction,
                     footprint_mm / (1.6 * config.max_height_fraction)))


def draw_cell(spec: ModuleSpec, config: SimConfig, rng: np.random.Generator, stand: Stand | None = None,
              footprint_mm: float = 0.0) -> Cell:
    """Draw the module placement, the camera pose and the robot base pose (``stand``: how the
    module stands, default vertical on the table; ``footprint_mm``: its horizontal diagonal)."""
    stand = stand or Stand(np.eye(4), 0.0, spec.height_mm, "vertical")
    yaw = float(rng.uniform(0, 360))  # drawn even when fixed, so the rest of the draw is the same
    if config.yaw_deg is not None:
        yaw = float(config.yaw_deg)
    r = float(rng.uniform(*config.offset_mm))
    phi = rng.uniform(0, 2 * np.pi)
    off = r * np.array([np.cos(phi), np.sin(phi)])
    stand_to_object = make_transform(rot_z(yaw)[:3, :3], [off[0], off[1], 0.0])
    canonical_to_object = stand_to_object if stand.is_identity else stand_to_object @ stand.canonical_to_stand

    el = float(rng.uniform(*config.elevation_deg))
    target = np.array([0.0, 0.0, stand.base_mm + 0.5 * stand.height_mm])
    e = np.radians(el)
    dist = working_distance(stand.base_mm + stand.height_mm, config, footprint_mm)
    centre = target + dist * np.array([np.cos(e), 0.0, np.sin(e)])
    z = unit(target - centre)
    x = unit(np.cross(z, [0.0, 0.0, 1.0]))
    y = np.cross(z, x)
    R_cam_to_obj = np.c_[x, y, z]
    # small mounting error of the optical axis (the centre stays in the object xz plane)
    tilt = rotation_about(rng.normal(size=3), np.radians(rng.uniform(0, config.camera_tilt_deg)))
    R_cam_to_obj = R_cam_to_obj @ tilt
    camera_to_object = make_transform(R_cam_to_obj, centre)
    object_to_camera = np.linalg.inv(camera_to_object)
    object_to_camera[3] = [0, 0, 0, 1]

    # robot base beside the table: table axis ~800 mm in front of the base, table top 50-150 mm lower
    base_yaw = float(rng.uniform(-180, 180))
    object_to_robot = make_transform(rot_z(base_yaw)[:3, :3],
                                     [rng.uniform(600, 900), rng.uniform(-300, 300), rng.uniform(-150, -50)])
    camera_to_robot = object_to_robot @ camera_to_object
    return Cell(canonical_to_object, stand_to_object, object_to_camera, camera_to_robot, yaw, off, el, dist)


def table_mesh(config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """The turntable top: a disc of ``table_radius_mm`` whose top is the plane z = 0 (object frame)."""
    return cylinder(0.0, 0.0, config.table_radius_mm, -config.table_thickness_mm, 0.0, n=180)


def clamp_mesh(spec: ModuleSpec, config: SimConfig, stand_to_object: np.ndarray, stand: Stand | None = None):
    """Clamp posts at both +-x ends of the module (two each), fixed to the table (object frame),
    clear of it by ``clamp_clearance_mm``.

    ``stand_to_object``: the placement on the table; ``stand``: how the module stands (default
    vertical on the table)."""
    W2 = spec.cell_width_mm / 2 + spec.end_plate_margin_mm
    x = W2 + config.clamp_clearance_mm + config.clamp_post_radius_mm
    fy = config.clamp_post_y_fraction
    horizontal = stand is not None and stand.orientation == "horizontal"
    span = spec.height_mm if horizontal else spec.cell_height_mm  # the footprint's y extent
    ys = (-fy * span, fy * span)
    h = 0.6 * (stand.base_mm + stand.height_mm if stand is not None else spec.height_mm)
    Vs, Fs, n = [], [], 0
    for sx in (-1, 1):
        for y in ys:
            c = apply(stand_to_object, np.array([[sx * x, y, 0.0]]))[0]
            V, F = cylinder(c[0], c[1], config.clamp_post_radius_mm, 0.0, h, n=24)
            Vs.append(V)
            Fs.append(F + n)
            n += len(V)
    return np.concatenate(Vs), np.concatenate(Fs)
