"""A virtual structured-light camera (Zivid-Two-like pinhole) that ray-casts a scene with
Open3D's RaycastingScene and adds the sensor's artefacts: depth noise along the ray that grows
at oblique incidence, dropout at grazing incidence, and flying (mixed) pixels at depth edges.

Camera frame: OpenCV optical frame (x right, y down, z forward), mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..transforms import apply, unit
from ._config import SimConfig

__all__ = ["CameraModel", "RawCapture", "capture", "make_scene"]


@dataclass(frozen=True)
class CameraModel:
    """Pinhole intrinsics at full resolution (pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_config(cls, config: SimConfig) -> CameraModel:
        w, h, f = config.image_width, config.image_height, config.focal_px
        return cls(w, h, f, f, (w - 1) / 2, (h - 1) / 2)

    def K(self, stride: int = 1) -> np.ndarray:
        """3x3 intrinsic matrix of the image sampled every ``stride`` pixels (pixel centres)."""
        s = float(stride)
        return np.array([[self.fx / s, 0, (self.cx - (s - 1) / 2) / s],
                         [0, self.fy / s, (self.cy - (s - 1) / 2) / s],
                         [0, 0, 1.0]])

    def shape(self, stride: int = 1) -> tuple[int, int]:
        """(rows, cols) of the image at ``stride``."""
        return len(range(0, self.height, stride)), len(range(0, self.width, stride))

    def pixel_rays(self, stride: int = 1, sub: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """Unit ray directions (rows, cols, 3) in the camera frame through the sampled pixels,
        offset by ``sub`` = (du, dv) in full-resolution pixels."""
        u = np.arange(0, self.width, stride) + (stride - 1) / 2 + sub[0]
        v = np.arange(0, self.height, stride) + (stride - 1) / 2 + sub[1]
        U, V = np.meshgrid(u, v)
        d = np.stack([(U - self.cx) / self.fx, (V - self.cy) / self.fy, np.ones_like(U)], axis=-1)
        return unit(d)

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Full-resolution pixel coordinates (N, 2) of camera-frame points (N, 3)."""
        p = np.asarray(p_cam, float)
        return np.c_[self.fx * p[:, 0] / p[:, 2] + self.cx, self.fy * p[:, 1] / p[:, 2] + self.cy]

    def in_image(self, p_cam: np.ndarray) -> np.ndarray:
        uv = self.project(p_cam)
        return (p_cam[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= self.width - 1) \
            & (uv[:, 1] >= 0) & (uv[:, 1] <= self.height - 1)


@dataclass(frozen=True)
class RawCapture:
    """One organized capture (rows, cols) at a stride; camera frame, mm.

    Attributes
    ----------
    xyz : ndarray, (rows, cols, 3) measured points, NaN where no return
    clean : ndarray, (rows, cols, 3) the noise-free hit points (NaN where the ray hit nothing)
    geometry : ndarray, (rows, cols) int, Open3D geometry id hit (-1: none)
    primitive : ndarray, (rows, cols) int, triangle hit
    cos_incidence : ndarray, (rows, cols)
    flying : ndarray, (rows, cols) bool, pixels turned into flying pixels
    rays_scene : ndarray, (rows, cols, 3) ray directions in the scene frame
    origin_scene : ndarray, (3,) camera centre in the scene frame
    """

    xyz: np.ndarray
    clean: np.ndarray
    geometry: np.ndarray
    primitive: np.ndarray
    cos_incidence: np.ndarray
    flying: np.ndarray
    rays_scene: np.ndarray
    origin_scene: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.xyz[..., 0])


def make_scene(meshes: list[tuple[np.ndarray, np.ndarray]]):
    """An Open3D RaycastingScene holding ``meshes`` (V, F) in order; geometry id = list index."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for V, F in meshes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(V, np.float32)),
                            o3d.core.Tensor(np.asarray(F, np.uint32)))
    return scene


def cast(scene, origin: np.ndarray, dirs: np.ndarray) -> dict[str, np.ndarray]:
    """Cast rays from ``origin`` (3,) along ``dirs`` (..., 3); returns t, geometry, primitive, normal."""
    import open3d as o3d

    shp = dirs.shape[:-1]
    rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], axis=-1).reshape(-1, 6)
    ans = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    inv = o3d.t.geometry.RaycastingScene.INVALID_ID
    g = ans["geometry_ids"].numpy().astype(np.int64)
    g[g == inv] = -1
    return {"t": ans["t_hit"].numpy().astype(float).reshape(shp), "geometry": g.reshape(shp),
            "primitive": ans["primitive_ids"].numpy().astype(np.int64).reshape(shp),
            "normal": ans["primitive_normals"].numpy().astype(float).reshape(*shp, 3)}


def _flying_pixels(t: np.ndarray, valid: np.ndarray, config: SimConfig, rng: np.random.Generator):
    """Pick foreground pixels at depth edges and push them part-way toward the background.

    Returns the new depth (rows, cols) and the mask of flying pixels.
    """
    big = 1e9  # "no return": farther than anything
    far = np.where(valid, t, big)
    pad = np.pad(far, 1, constant_values=big)
    nbs = np.stack([pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]])
    jump = (nbs - far[None]) > config.edge_jump_mm
    edge = valid & jump.any(axis=0)
    cand = np.flatnonzero(edge)
    n = min(len(cand), int(round(config.flying_pixel_fraction * valid.sum())))
    fly = np.zeros(t.shape, bool)
    t_new = far.copy()
    if n:
        pick = rng.choice(cand, n, replace=False)
        fly.flat[pick] = True
        f0 = far.flat[pick]
        nb = nbs.reshape(4, -1)[:, pick]
        # background depth: the farthest jumping neighbour, at most 80 mm behind (none: 10..80 mm)
        nb = np.where(nb >= big, f0 + rng.uniform(10, 80, nb.shape), np.minimum(nb, f0 + 80.0))
        bg = np.where(jump.reshape(4, -1)[:, pick], nb, -big).max(axis=0)
        t_new.flat[pick] = f0 + rng.uniform(0.1, 0.9, n) * (bg - f0)
    return t_new, fly.reshape(t.shape)


def capture(scene, camera_to_scene: np.ndarray, camera: CameraModel, stride: int, config: SimConfig,
            rng: np.random.Generator) -> RawCapture:
    """Ray-cast one organized capture with the camera at pose ``camera_to_scene`` (4x4).

    Parameters
    ----------
    scene : open3d.t.geometry.RaycastingScene
    camera_to_scene : ndarray, shape (4, 4)
    camera : CameraModel
    stride : int
        Pixel stride (1: 1944 x 1200).
    config : SimConfig
        Noise settings (depth_noise_mm, dropout_*_deg, flying_pixel_fraction, ...).
    rng : numpy Generator

    Returns
    -------
    RawCapture
    """
    d_cam = camera.pixel_rays(stride)
    R, o = camera_to_scene[:3, :3], camera_to_scene[:3, 3]
    d_scene = apply(R, d_cam, rotate_only=True)
    hit = cast(scene, o, d_scene)
    hitmask = np.isfinite(hit["t"])
    t = np.where(hitmask, hit["t"], 0.0)
    cosi = np.abs(np.einsum("...k,...k->...", hit["normal"], d_scene))
    cosi = np.where(hitmask, cosi, 0.0)
    inc = np.degrees(np.arccos(np.clip(cosi, 0, 1)))
    span = max(config.dropout_end_deg - config.dropout_start_deg, 1e-6)
    p_drop = np.clip((inc - config.dropout_start_deg) / span, 0, 1)
    valid = hitmask & (rng.random(t.shape) >= p_drop)
    t_fly, fly = _flying_pixels(t, valid, config, rng)
    sigma = config.depth_noise_mm * np.minimum(1.0 / np.maximum(cosi, 1e-6), config.noise_max_factor)
    t_meas = t_fly + np.where(fly, 0.0, sigma * rng.standard_normal(t.shape))
    clean = np.where(hitmask[..., None], t[..., None] * d_cam, np.nan)
    xyz = np.where(valid[..., None], t_meas[..., None] * d_cam, np.nan)
    return RawCapture(xyz, clean, hit["geometry"], hit["primitive"], cosi, fly & valid, d_scene, o)
