"""Seeded synthetic organized captures of a checkerboard for the calibration tests.

A pinhole camera (no distortion) looks at a printed checkerboard (black origin corner square,
white border) with depth noise along the ray; an optional table plane (grey) lies under it.
Board frame as in ``batloc.calibration._board``: x along cols, y along rows, z into the board.
"""
from __future__ import annotations

import numpy as np

from batloc.io import Board
from batloc.transforms import make_transform

K_DEFAULT = np.array([[660.0, 0, 255.5], [0, 660.0, 191.5], [0, 0, 1]])
SIZE_DEFAULT = (512, 384)  # (W, H)


def look_at(eye, target, up=(0, 0, 1)) -> np.ndarray:
    """camera_to_world for a camera at ``eye`` looking at ``target`` (OpenCV axes, y down)."""
    eye, target, up = (np.asarray(v, float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_transform(np.column_stack([x, y, z]), eye)


def _board_hit(board: Board, B2C, d, border_mm):
    """Ray parameters s (...), board coords (..., 2) for rays d (..., 3) from the origin."""
    R, t = B2C[:3, :3], B2C[:3, 3]
    n = R[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (n @ t) / (d @ n)
    p = d * s[..., None]
    b = (p - t) @ R
    cols, rows = board.inner_corners
    sq = board.square_mm
    lo, hix, hiy = -sq - border_mm, cols * sq + border_mm, rows * sq + border_mm
    inside = (s > 0) & (b[..., 0] >= lo) & (b[..., 0] <= hix) & (b[..., 1] >= lo) & (b[..., 1] <= hiy)
    return s, b, inside


def _board_color(board: Board, b):
    cols, rows = board.inner_corners
    sq = board.square_mm
    j = np.floor(b[..., 0] / sq)
    i = np.floor(b[..., 1] / sq)
    in_squares = (j >= -1) & (j <= cols - 1) & (i >= -1) & (i <= rows - 1)
    black = in_squares & ((i + j) % 2 == 0)
    return np.where(black, 25.0, 230.0)


def render_capture(board: Board, board_to_camera: np.ndarray, rng: np.random.Generator, *,
                   K=K_DEFAULT, size=SIZE_DEFAULT, noise_mm=0.1, border_mm=15.0, supersample=2,
                   table_to_camera: np.ndarray | None = None, table_radius_mm=250.0):
    """Organized capture (xyz (H, W, 3) float mm NaN = none, rgb (H, W, 3) uint8) of the board."""
    W, H = size
    Ki = np.linalg.inv(K)
    uu, vv = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    # colour: supersampled
    offs = (np.arange(supersample) + 0.5) / supersample - 0.5
    gray = np.zeros((H, W))
    for ou in offs:
        for ov in offs:
            d = np.stack([uu + ou, vv + ov, np.ones_like(uu)], -1) @ Ki.T
            s, b, inside = _board_hit(board, board_to_camera, d, border_mm)
            g = np.full((H, W), 10.0)
            g[inside] = _board_color(board, b[inside])
            if table_to_camera is not None:
                st, bt, int_ = _board_hit(Board((1, 1), 1.0), table_to_camera, d, 0.0)
                on_t = (~inside) & (st > 0) & (np.hypot(bt[..., 0], bt[..., 1]) < table_radius_mm)
                g[on_t] = 120.0
            gray += g
    gray /= len(offs) ** 2
    d = np.stack([uu, vv, np.ones_like(uu)], -1) @ Ki.T
    s, b, inside = _board_hit(board, board_to_camera, d, border_mm)
    xyz = np.full((H, W, 3), np.nan)
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    xyz[inside] = d[inside] * s[inside, None]
    if table_to_camera is not None:
        st, bt, _ = _board_hit(Board((1, 1), 1.0), table_to_camera, d, 0.0)
        on_t = (~inside) & (st > 0) & (np.hypot(bt[..., 0], bt[..., 1]) < table_radius_mm)
        xyz[on_t] = d[on_t] * st[on_t, None]
    xyz += dn * rng.normal(0, noise_mm, (H, W, 1))
    gray = gray + rng.normal(0, 2.0, gray.shape)
    rgb = np.repeat(np.clip(gray, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    return xyz.astype(np.float32), rgb


def turntable_scene(seed=0, angles=(0, 60, 120, 180, 240, 300), board=None, elevation_deg=40.0,
                    distance_mm=650.0, **kw):
    """Captures of a board lying on a turntable; returns (board, captures, angles, object_to_camera,
    board_to_object)."""
    rng = np.random.default_rng(seed)
    board = board or Board((9, 6), 20.0, 3.0)
    el = np.deg2rad(elevation_deg)
    eye = np.array([distance_mm * np.cos(el), 15.0, distance_mm * np.sin(el)])
    C2O = look_at(eye, [0.0, 5.0, 10.0])
    # the contract's object x: horizontal projection of the axis -> camera-centre direction
    from batloc.transforms import rot_z

    phi = np.degrees(np.arctan2(eye[1], eye[0]))
    O2C = np.linalg.inv(C2O) @ rot_z(phi)
    cols, rows = board.inner_corners
    yaw = np.deg2rad(17.0)
    Rb = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]) \
        @ np.diag([1.0, -1.0, -1.0])
    centre_b = np.array([(cols - 1) * board.square_mm / 2, (rows - 1) * board.square_mm / 2, 0])
    t = np.array([12.0, -8.0, board.thickness_mm]) - Rb @ centre_b
    B2O = rot_z(-phi) @ make_transform(Rb, t)

    caps = []
    for a in angles:
        B2C = O2C @ rot_z(a) @ B2O
        T2C = O2C @ rot_z(a)
        caps.append(render_capture(board, B2C, rng, table_to_camera=T2C, **kw))
    return board, caps, list(angles), O2C, B2O


def random_rotation(rng, max_deg):
    from scipy.spatial.transform import Rotation

    v = rng.normal(size=3)
    v *= np.deg2rad(rng.uniform(0.3, 1.0) * max_deg) / np.linalg.norm(v)
    return Rotation.from_rotvec(v).as_matrix()


def handeye_scene(seed=0, n_poses=10, board=None, **kw):
    """Captures of a board on a robot flange; returns (board, captures, flange_to_robot list,
    camera_to_robot, board_to_flange)."""
    rng = np.random.default_rng(seed)
    board = board or Board((9, 6), 20.0, 3.0)
    cols, rows = board.inner_corners
    # camera at the robot's side, looking at a working volume centred at (600, 0, 300)
    C2R = look_at([600.0, -650.0, 650.0], [600.0, 0.0, 300.0])
    centre_b = np.array([(cols - 1) * board.square_mm / 2, (rows - 1) * board.square_mm / 2, 0])
    B2F = make_transform(random_rotation(rng, 10) @ np.diag([1.0, -1.0, -1.0]),
                         [5.0, -3.0, 40.0])
    B2F[:3, 3] -= B2F[:3, :3] @ centre_b
    R2C = np.linalg.inv(C2R)
    caps, poses = [], []
    while len(poses) < n_poses:
        # board facing the camera: board z (into the board) roughly along the camera's +z
        R_face = C2R[:3, :3] @ random_rotation(rng, 30)
        R_b = R_face
        centre = np.array([600.0, 0.0, 300.0]) + rng.uniform(-60, 60, 3)
        B2R = make_transform(R_b, centre - R_b @ centre_b)
        F2R = B2R @ np.linalg.inv(B2F)
        poses.append(F2R)
        caps.append(render_capture(board, R2C @ B2R, rng, **kw))
    return board, caps, poses, C2R, B2F


def write_folder(folder, board: Board, captures, *, angles_deg=None, flange_to_robot=None):
    """A captures folder as the contract gives it, written uncompressed (fast; the library's
    compressed writer, ``batloc.io.write_captures``, is exercised by the twin tests)."""
    import json
    from pathlib import Path

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i, (xyz, rgb) in enumerate(captures):
        names.append(f"capture_{i:02d}.npz")
        np.savez(folder / names[-1], xyz=np.asarray(xyz, np.float32), rgb=np.asarray(rgb, np.uint8))
    d = {"board": {"inner_corners": list(board.inner_corners), "square_mm": board.square_mm,
                   "thickness_mm": board.thickness_mm}, "files": names}
    if angles_deg is not None:
        d["angles_deg"] = [float(a) for a in angles_deg]
    if flange_to_robot is not None:
        d["flange_to_robot"] = [np.asarray(T).tolist() for T in flange_to_robot]
    (folder / "captures.json").write_text(json.dumps(d))
