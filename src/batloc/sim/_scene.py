"""The disassembly cell around the module: turntable top, clamp posts, the module's placement on
the table, the fixed camera (object_to_camera) and the robot base (camera_to_robot).

Object frame (docs/conventions.md): origin on the turntable axis in the table-top plane, +z up,
+x the horizontal projection of the direction from the axis toward the camera centre at angle 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..transforms import make_transform, rot_z
from ._linalg import transform_points
from ._config import ModuleSpec, SimConfig
from ._mesh import cylinder

__all__ = ["Cell", "draw_cell", "working_distance", "table_mesh", "clamp_mesh", "axis_angle"]


def axis_angle(axis, angle_deg: float) -> np.ndarray:
    """3x3 rotation about ``axis`` by ``angle_deg`` (Rodrigues)."""
    k = np.asarray(axis, float)
    k = k / np.linalg.norm(k)
    a = np.radians(angle_deg)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * Kx + (1 - np.cos(a)) * Kx @ Kx


@dataclass(frozen=True)
class Cell:
    """True geometry of the cell (all 4x4, mm).

    Attributes
    ----------
    reference_to_object : the module's placement on the table (yaw about z, offset from the axis)
    object_to_camera : the fixed camera seeing the table at angle 0
    camera_to_robot : the camera in the robot base frame
    yaw_deg, offset_mm : the placement's yaw and horizontal offset (2,) from the axis
    elevation_deg : camera elevation above the table plane
    working_distance_mm : camera centre to the module's centre
    """

    reference_to_object: np.ndarray
    object_to_camera: np.ndarray
    camera_to_robot: np.ndarray
    yaw_deg: float
    offset_mm: np.ndarray
    elevation_deg: float
    working_distance_mm: float


def working_distance(spec: ModuleSpec, config: SimConfig) -> float:
    """Camera centre to module centre (mm): ``working_distance_mm``, farther for a module too tall
    to leave the table around the axis in view (height > ``max_height_fraction`` of the distance)."""
    return float(max(config.working_distance_mm, spec.height_mm / config.max_height_fraction))


def draw_cell(spec: ModuleSpec, config: SimConfig, rng: np.random.Generator) -> Cell:
    """Draw the module placement, the camera pose and the robot base pose."""
    yaw = float(rng.uniform(0, 360))  # drawn even when fixed, so the rest of the draw is the same
    if config.yaw_deg is not None:
        yaw = float(config.yaw_deg)
    r = float(rng.uniform(*config.offset_mm))
    phi = rng.uniform(0, 2 * np.pi)
    off = r * np.array([np.cos(phi), np.sin(phi)])
    reference_to_object = make_transform(rot_z(yaw)[:3, :3], [off[0], off[1], 0.0])

    el = float(rng.uniform(*config.elevation_deg))
    target = np.array([0.0, 0.0, 0.5 * spec.height_mm])
    e = np.radians(el)
    dist = working_distance(spec, config)
    centre = target + dist * np.array([np.cos(e), 0.0, np.sin(e)])
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_cam_to_obj = np.c_[x, y, z]
    # small mounting error of the optical axis (the centre stays in the object xz plane)
    tilt = axis_angle(rng.normal(size=3), rng.uniform(0, config.camera_tilt_deg))
    R_cam_to_obj = R_cam_to_obj @ tilt
    camera_to_object = make_transform(R_cam_to_obj, centre)
    object_to_camera = np.linalg.inv(camera_to_object)
    object_to_camera[3] = [0, 0, 0, 1]

    # robot base beside the table: table axis ~800 mm in front of the base, table top 50-150 mm lower
    base_yaw = float(rng.uniform(-180, 180))
    object_to_robot = make_transform(rot_z(base_yaw)[:3, :3],
                                     [rng.uniform(600, 900), rng.uniform(-300, 300), rng.uniform(-150, -50)])
    camera_to_robot = object_to_robot @ camera_to_object
    return Cell(reference_to_object, object_to_camera, camera_to_robot, yaw, off, el, dist)


def table_mesh(config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """The turntable top: a disc of ``table_radius_mm`` whose top is the plane z = 0 (object frame)."""
    return cylinder(0.0, 0.0, config.table_radius_mm, -config.table_thickness_mm, 0.0, n=180)


def clamp_mesh(spec: ModuleSpec, config: SimConfig, reference_to_object: np.ndarray):
    """Clamp posts at both +-x ends of the module (two each), fixed to the table (object frame)."""
    W2 = spec.cell_width_mm / 2 + spec.end_plate_margin_mm
    x = W2 + config.clamp_clearance_mm + config.clamp_post_radius_mm
    fy = config.clamp_post_y_fraction
    ys = (-fy * spec.cell_height_mm, fy * spec.cell_height_mm)
    h = 0.6 * spec.height_mm
    Vs, Fs, n = [], [], 0
    for sx in (-1, 1):
        for y in ys:
            c = transform_points(reference_to_object, np.array([[sx * x, y, 0.0]]))[0]
            V, F = cylinder(c[0], c[1], config.clamp_post_radius_mm, 0.0, h, n=24)
            Vs.append(V)
            Fs.append(F + n)
            n += len(V)
    return np.concatenate(Vs), np.concatenate(Fs)
