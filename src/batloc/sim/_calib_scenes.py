"""Calibration scenes with truth: a checkerboard (printed texture with a white border) lying on
the turntable, captured at several table angles, and one fixed to the robot flange, captured at
many robot poses. Captures are organized (rows, cols) like a structured-light camera gives them:
xyz in the camera frame (NaN = no return) and an rgb image in which OpenCV finds the board.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..io import Board
from ..transforms import apply, make_transform, rot_z, rotation_about
from ._camera import CameraModel, capture, make_scene
from ._config import SimConfig
from ._mesh import chamfered_box
from ._scene import table_mesh

__all__ = ["CalibrationScene", "turntable_scene", "handeye_scene", "board_mesh", "board_albedo"]

_SUB = 3          # sub-pixel samples per axis for the board's anti-aliased texture
_WHITE, _BLACK, _TABLE, _BACK = 0.92, 0.08, 0.45, 0.03


@dataclass(frozen=True)
class CalibrationScene:
    """Captures of a checkerboard with the true poses.

    Attributes
    ----------
    board : Board
    captures : list of (xyz (rows, cols, 3) float32 mm NaN = no return, rgb (rows, cols, 3) uint8)
    board_to_camera : list of (4, 4), the board's true pose in each capture
    angles_deg : list of float or None (turntable scene)
    flange_to_robot : list of (4, 4) or None (hand-eye scene)
    board_to_object : (4, 4) or None, the board's pose on the table (turntable scene)
    board_to_flange : (4, 4) or None, the board's mount on the flange (hand-eye scene)
    object_to_camera, camera_to_robot : (4, 4), the true calibration
    stride : int, pixel stride of the captures
    """

    board: Board
    captures: list
    board_to_camera: list
    angles_deg: list | None
    flange_to_robot: list | None
    board_to_object: np.ndarray | None
    board_to_flange: np.ndarray | None
    object_to_camera: np.ndarray
    camera_to_robot: np.ndarray
    stride: int


def _board_extent(board: Board, border: float) -> tuple[float, float, float, float]:
    cols, rows = board.inner_corners
    s = board.square_mm
    return -s - border, cols * s + border, -s - border, rows * s + border


def _outline(board: Board, border: float) -> np.ndarray:
    """The board's four outer corners (4, 3) in the board frame."""
    x0, x1, y0, y1 = _board_extent(board, border)
    return np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]], float)


def _in_view(camera: CameraModel, p_cam: np.ndarray, margin: float = 0.03) -> bool:
    """True when camera-frame points (N, 3) are in front and inside the image by ``margin`` (of the width)."""
    if not np.all(p_cam[:, 2] > 0):
        return False
    uv = camera.project(p_cam)
    m = margin * camera.width
    return bool(np.all((uv[:, 0] > m) & (uv[:, 0] < camera.width - m) & (uv[:, 1] > m)
                       & (uv[:, 1] < camera.height - m)))


def board_mesh(board: Board, border: float) -> tuple[np.ndarray, np.ndarray]:
    """Board body in the board frame: printed face in the plane z = 0 facing +z, inner corner
    (0, 0) at the origin, x along the columns, thickness below (z < 0)."""
    x0, x1, y0, y1 = _board_extent(board, border)
    return chamfered_box((x0, y0, -board.thickness_mm), (x1, y1, 0.0), 0.0, step=1e3)


def board_albedo(board: Board, border: float, xy: np.ndarray) -> np.ndarray:
    """Reflectance of the printed face at board coordinates ``xy`` (..., 2): checker squares
    (the square touching corner (0, 0) from -x, -y is black), white border, ``nan`` off the board."""
    cols, rows = board.inner_corners
    s = board.square_mm
    x0, x1, y0, y1 = _board_extent(board, border)
    x, y = xy[..., 0], xy[..., 1]
    on = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    sq = (x >= -s) & (x < cols * s) & (y >= -s) & (y < rows * s)
    black = ((np.floor(x / s) + np.floor(y / s)) % 2) == 0
    a = np.where(sq & black, _BLACK, _WHITE)
    return np.where(on, a, np.nan)


def _render(cap, scene_meshes_ids: dict, board: Board, border: float, board_to_scene: np.ndarray,
            camera: CameraModel, stride: int, camera_to_scene: np.ndarray,
            rng: np.random.Generator) -> np.ndarray:
    """The rgb image of a capture: Lambertian shading of the albedo with the light at the camera,
    the board's texture anti-aliased by sub-pixel sampling of its plane, sensor noise."""
    g = cap.geometry
    alb = np.full(g.shape, _BACK)
    alb[g == scene_meshes_ids["table"]] = _TABLE
    on_board = g == scene_meshes_ids["board"]
    alb[on_board] = _WHITE  # board edges (sides)
    # pixels near the board: average the texture over sub-pixel rays hitting its printed plane
    near = on_board.copy()
    near[1:] |= on_board[:-1]
    near[:-1] |= on_board[1:]
    near[:, 1:] |= on_board[:, :-1]
    near[:, :-1] |= on_board[:, 1:]
    if near.any():
        R, o = camera_to_scene[:3, :3], camera_to_scene[:3, 3]
        scene_to_board = np.linalg.inv(board_to_scene)
        o_b = apply(scene_to_board, o[None])[0]
        rr, cc = np.nonzero(near)
        u0 = cc * stride + (stride - 1) / 2
        v0 = rr * stride + (stride - 1) / 2
        M = scene_to_board[:3, :3] @ R  # camera -> board rotation
        acc = np.zeros(len(rr))
        offs = (np.arange(_SUB) + 0.5) / _SUB - 0.5
        base = alb[near]
        for du in offs * stride:
            x = (u0 + du - camera.cx) / camera.fx
            for dv in offs * stride:
                y = (v0 + dv - camera.cy) / camera.fy
                d = x[:, None] * M[:, 0] + y[:, None] * M[:, 1] + M[:, 2]  # un-normalised ray, board frame
                lam = -o_b[2] / d[:, 2]
                xy = o_b[:2] + lam[:, None] * d[:, :2]
                a = board_albedo(board, border, xy)
                acc += np.where(np.isfinite(a) & (lam > 0), a, base)
        alb[near] = acc / _SUB**2
    shade = 0.3 + 0.7 * np.clip(cap.cos_incidence, 0, 1)
    img = 255 * alb * np.where(g >= 0, shade, 1.0) + rng.normal(0, 2.0, g.shape)
    return np.repeat(np.clip(np.round(img), 0, 255).astype(np.uint8)[..., None], 3, axis=2)


def _board(config: SimConfig, which: str) -> Board:
    if which == "turntable":
        return Board(tuple(config.turntable_board_corners), config.turntable_board_square_mm,
                     config.board_thickness_mm)
    return Board(tuple(config.handeye_board_corners), config.handeye_board_square_mm, config.board_thickness_mm)


def _turntable_boards(config: SimConfig):
    """The configured turntable board, then smaller ones (for a camera aimed high at a tall module)."""
    yield _board(config, "turntable")
    for cols, rows, sq in ((5, 4, 28.0), (5, 4, 22.0), (4, 3, 20.0)):  # odd x even: no 180° symmetry
        yield Board((cols, rows), sq, config.board_thickness_mm)


def _place_on_table(board: Board, border: float, object_to_camera: np.ndarray, camera: CameraModel,
                    angles, rng: np.random.Generator, tries: int = 200) -> np.ndarray | None:
    """A board_to_object pose lying on the table off the axis (so the axis is observable) and in
    view at every angle; None when none is found."""
    cols, rows = board.inner_corners
    centre_b = np.array([(cols - 1) / 2, (rows - 1) / 2, 0.0]) * board.square_mm
    outline = _outline(board, border)
    for trial in range(tries):
        R = rot_z(rng.uniform(0, 360))[:3, :3]
        r, phi = rng.uniform(40, 90) * (1 - trial / tries), rng.uniform(0, 2 * np.pi)
        t = np.array([r * np.cos(phi), r * np.sin(phi), board.thickness_mm]) - R @ centre_b
        T = make_transform(R, t)
        if all(_in_view(camera, apply(object_to_camera @ rot_z(a) @ T, outline)) for a in angles):
            return T
    return None


def turntable_scene(object_to_camera: np.ndarray, camera_to_robot: np.ndarray, camera: CameraModel,
                    config: SimConfig, rng: np.random.Generator) -> CalibrationScene:
    """The board lying on the (empty) turntable, off the axis, captured at equally spaced angles."""
    border = config.board_border_mm
    angles = list(np.arange(config.n_turntable_captures) * 360.0 / config.n_turntable_captures)
    board_to_object = None
    for board in _turntable_boards(config):
        board_to_object = _place_on_table(board, border, object_to_camera, camera, angles, rng)
        if board_to_object is not None:
            break
    if board_to_object is None:
        raise InputError(None, "no checkerboard fits in the camera's view at every table angle; "
                         "simulate without calibration captures or with fewer turntable captures")
    Vb, Fb = board_mesh(board, border)
    scene = make_scene([table_mesh(config), (apply(board_to_object, Vb), Fb)])
    ids = {"table": 0, "board": 1}
    camera_to_object = np.linalg.inv(object_to_camera)
    caps, poses = [], []
    for a in angles:
        c2s = rot_z(-a) @ camera_to_object
        cap = capture(scene, c2s, camera, config.calib_stride, config, rng)
        rgb = _render(cap, ids, board, border, board_to_object, camera, config.calib_stride, c2s, rng)
        caps.append((cap.xyz.astype(np.float32), rgb))
        poses.append(object_to_camera @ rot_z(a) @ board_to_object)
    return CalibrationScene(board, caps, poses, [float(a) for a in angles], None, board_to_object, None,
                            object_to_camera, camera_to_robot, config.calib_stride)


def _handeye_pose(board: Board, border: float, camera: CameraModel, camera_to_object: np.ndarray,
                  config: SimConfig, rng: np.random.Generator) -> np.ndarray:
    """A board_to_camera pose facing the camera, tilted, inside the field of view, clear of the
    table (at least ``handeye_clearance_mm`` above its top)."""
    x0, x1, y0, y1 = _board_extent(board, border)
    outline = _outline(board, border)
    centre_b = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
    for _ in range(1000):
        R0 = np.diag([1.0, -1.0, -1.0])  # printed face toward the camera
        R = rotation_about([*rng.normal(size=2), 0.0], np.radians(rng.uniform(*config.handeye_tilt_deg))) @ R0 \
            @ rot_z(rng.uniform(-40, 40))[:3, :3]
        d = rng.uniform(*config.handeye_distance_mm)
        uv = rng.uniform([0.25, 0.15], [0.75, 0.65]) * [camera.width, camera.height]
        ray = np.array([(uv[0] - camera.cx) / camera.fx, (uv[1] - camera.cy) / camera.fy, 1.0])
        c = d * ray / np.linalg.norm(ray)
        T = make_transform(R, c - R @ centre_b)
        corners = apply(T, outline)
        above = apply(camera_to_object, corners)[:, 2].min() > config.handeye_clearance_mm
        if above and _in_view(camera, corners):
            return T
    raise InputError(None, "could not place the hand-eye board in the camera's view; "
                     "simulate without calibration captures")


def handeye_scene(object_to_camera: np.ndarray, camera_to_robot: np.ndarray, camera: CameraModel,
                  config: SimConfig, rng: np.random.Generator) -> CalibrationScene:
    """The board on the robot flange, shown to the fixed camera at ``n_handeye_captures`` poses
    (the empty turntable in the background)."""
    board = _board(config, "handeye")
    border = config.board_border_mm
    # the board's mount: 60 mm in front of the flange, turned, its centre near the flange axis
    x0, x1, y0, y1 = _board_extent(board, border)
    R_bf = rotation_about([1, 0, 0], np.radians(180.0)) @ rot_z(rng.uniform(0, 360))[:3, :3]
    board_to_flange = make_transform(R_bf, -R_bf @ np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
                                     + [0, 0, 60.0])
    flange_to_board = np.linalg.inv(board_to_flange)
    Vb, Fb = board_mesh(board, border)
    camera_to_object = np.linalg.inv(object_to_camera)
    table_cam = table_mesh(config)
    table_cam = (apply(object_to_camera, table_cam[0]), table_cam[1])
    caps, poses, flanges = [], [], []
    ids = {"table": 0, "board": 1}
    for _ in range(config.n_handeye_captures):
        b2c = _handeye_pose(board, border, camera, camera_to_object, config, rng)
        scene = make_scene([table_cam, (apply(b2c, Vb), Fb)])
        cap = capture(scene, np.eye(4), camera, config.calib_stride, config, rng)
        rgb = _render(cap, ids, board, border, b2c, camera, config.calib_stride, np.eye(4), rng)
        caps.append((cap.xyz.astype(np.float32), rgb))
        poses.append(b2c)
        f2r = camera_to_robot @ b2c @ flange_to_board
        f2r[3] = [0, 0, 0, 1]
        flanges.append(f2r)
    return CalibrationScene(board, caps, poses, None, flanges, None, board_to_flange,
                            object_to_camera, camera_to_robot, config.calib_stride)
