"""Step 1: the reference cloud of a module type, from its CAD mesh or from a scan of a good module.

From a mesh (:func:`sample_mesh`, :func:`visible_mask`): area-weighted uniform sampling, thinned
to one sample per voxel of the chosen spacing (or Open3D's Poisson-disk sampling); hidden point
removal (Katz, Tal and Basri 2007, Open3D's implementation; or exact ray casting) from viewpoints placed like the
real acquisition (``n_views`` turntable views of a camera at ``distance_mm`` and
``elevation_deg``, plus one from the top); the union of the visible points is kept, with the
triangles' normals oriented outward (toward the viewpoints that see them).

From a scan (a :class:`~batloc.io.Cloud` in the camera frame): the same preprocessing as
step 2 (:func:`batloc.acquisition.preprocess_scan`); the cloud stays in its own frame.

References are cached per module type: the key hashes the mesh (or cloud) bytes and the
configuration; ``cache_dir`` holds one ``.ply`` per key.
"""
from __future__ import annotations

import hashlib
import logging
import os
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .acquisition import PreprocessConfig, preprocess_scan
from .errors import InputError
from .io import MIN_EXTENT_MM, Cloud, read_cloud, read_reference_input, write_cloud

log = logging.getLogger(__name__)

__all__ = ["ReferenceConfig", "build_reference", "sample_mesh", "winding_is_outward", "reference_viewpoints",
           "visible_mask",
           "default_cache_dir", "cache_key"]

#: Bump when the algorithm changes so that old cache entries are not reused.
_CACHE_VERSION = "1"


class ReferenceConfig(BaseModel):
    """How a reference cloud is made (lengths in mm, angles in degrees).

    The viewpoints are in the reference frame, whose +z is the turntable's up axis
    (docs/conventions.md), aimed at the centre of the mesh's bounding box.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    spacing_mm: float = Field(1.0, gt=0, description="point spacing of the sampled reference")
    sampling: Literal["voxel", "poisson"] = Field(
        "voxel", description="voxel: area-weighted samples thinned to one per voxel of spacing_mm (fast); "
        "poisson: Open3D's Poisson-disk sampling (slower)")
    oversample: float = Field(3.0, ge=1, description="random samples per spacing_mm^2 of area before thinning")
    seed: int = Field(0, description="sampling seed (the reference is deterministic)")
    n_views: int = Field(8, ge=0, description="turntable views around the module")
    distance_mm: float = Field(700.0, gt=0, description="camera distance from the module centre")
    elevation_deg: float = Field(30.0, ge=-90, le=90, description="camera elevation above the horizontal")
    top_view: bool = Field(True, description="add a viewpoint straight above the module")
    visibility: Literal["hpr", "raycast"] = Field(
        "hpr", description="hpr: hidden point removal (Katz et al. 2007) on the samples; raycast: exact ray "
        "casting against the mesh")
    hpr_radius_factor: float = Field(1000.0, gt=0, description="Katz spherical-flip radius, x the cloud diameter "
                                     "(1000: precision 0.99, recall 0.96 against ray casting on the twin)")
    max_incidence_deg: float = Field(85.0, gt=0, le=90, description="drop points seen only at grazing "
                                     "angles above this (a camera gets no return there)")
    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig,
                                         description="filters for a scanned reference (step 2's)")
    scan_is_merged: bool = Field(True, description="a scanned reference is views merged all around "
                                 "(normals away from the axis), not one capture (normals toward the camera)")


_DEFAULT = ReferenceConfig()


# --------------------------------------------------------------------------- mesh sampling
def _check_mesh(V: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise InputError(None, f"a mesh needs vertices (V, 3) and triangles (F, 3); got {V.shape} and {F.shape}")
    if not np.all(np.isfinite(V)):
        raise InputError(None, "mesh vertices contain NaN or inf")
    if F.min() < 0 or F.max() >= len(V):
        raise InputError(None, "mesh triangles index vertices that do not exist")
    extent = float(np.max(np.ptp(V, axis=0)))
    if extent < MIN_EXTENT_MM:
        raise InputError(None, f"mesh extent is only {extent:.4g}: this looks like metres; batloc needs "
                         "millimetres (scale by 1000)")
    return V, F


def winding_is_outward(vertices: np.ndarray, triangles: np.ndarray) -> int:
    """Whether the triangles' winding gives outward normals.

    Vertices are merged by position (STL repeats them), then every edge must be used as often
    in one direction as in the other: true of closed, consistently wound surfaces, and of
    several such parts touching or overlapping (a module's cells share faces). A part wound
    inside-out as a whole is not detected.

    Returns
    -------
    int
        +1: the winding normals point outward; -1: inward (the signed volume is negative);
        0: the winding cannot be trusted (open or inconsistently wound mesh).
    """
    V, F = _check_mesh(vertices, triangles)
    _, vid = np.unique(np.round(V, 6), axis=0, return_inverse=True)
    Fm = vid.ravel()[F]
    Fm = Fm[(Fm[:, 0] != Fm[:, 1]) & (Fm[:, 1] != Fm[:, 2]) & (Fm[:, 0] != Fm[:, 2])]
    if len(Fm) < 4:
        return 0
    nv = int(Fm.max()) + 1
    a = np.concatenate([Fm[:, 0], Fm[:, 1], Fm[:, 2]])
    b = np.concatenate([Fm[:, 1], Fm[:, 2], Fm[:, 0]])
    und = np.minimum(a, b) * nv + np.maximum(a, b)
    _, inv = np.unique(und, return_inverse=True)
    balance = np.bincount(inv.ravel(), weights=np.where(a < b, 1.0, -1.0))
    if np.any(balance != 0):
        return 0
    p0, p1, p2 = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol = float(np.einsum("ij,ij->i", p0, np.cross(p1, p2)).sum()) / 6.0
    return 1 if vol > 0 else (-1 if vol < 0 else 0)


def sample_mesh(vertices: np.ndarray, triangles: np.ndarray, config: ReferenceConfig = _DEFAULT
                ) -> tuple[np.ndarray, np.ndarray]:
    """Uniform samples of a triangle mesh with their triangles' (unoriented) unit normals.

    Parameters
    ----------
    vertices : ndarray, shape (V, 3), mm
    triangles : ndarray, shape (F, 3), int
    config : ReferenceConfig
        ``spacing_mm``, ``sampling``, ``oversample``, ``seed``.

    Returns
    -------
    points : ndarray, shape (N, 3), mm
        About ``area / spacing_mm**2`` points on the surface (exactly on it: no averaging).
    normals : ndarray, shape (N, 3)
        Unit normals of the triangles the points lie on, signed by the triangles' winding.
    """
    V, F = _check_mesh(vertices, triangles)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cross = np.cross(b - a, c - a)
    dbl_area = np.linalg.norm(cross, axis=1)
    good = dbl_area > 1e-12
    if not good.any():
        raise InputError(None, "mesh has no triangle with a non-zero area")
    tri_n = np.zeros_like(cross)
    tri_n[good] = cross[good] / dbl_area[good, None]
    area = 0.5 * float(dbl_area.sum())
    s = config.spacing_mm
    if config.sampling == "poisson":
        import open3d as o3d

        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(F.astype(np.int32)))
        mesh.triangle_normals = o3d.utility.Vector3dVector(tri_n)
        n = max(10, int(round(area / (s * s * np.sqrt(3) / 2))))  # hexagonal packing at spacing s
        o3d.utility.random.seed(int(config.seed))
        pcd = mesh.sample_points_poisson_disk(n, init_factor=5, use_triangle_normal=True)
        return np.asarray(pcd.points, dtype=np.float64), np.asarray(pcd.normals, dtype=np.float64)
    rng = np.random.default_rng(config.seed)
    n = max(10, int(np.ceil(config.oversample * area / (s * s))))
    cdf = np.cumsum(dbl_area)
    tri = np.minimum(np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right"), len(F) - 1)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1.0
    u[flip], v[flip] = 1.0 - u[flip], 1.0 - v[flip]
    P = a[tri] + u[:, None] * (b - a)[tri] + v[:, None] * (c - a)[tri]
    # one sample per voxel: the one nearest the voxel centre
    ijk = np.floor(P / s)
    d2 = np.sum((P - (ijk + 0.5) * s) ** 2, axis=1)
    ijk = ijk.astype(np.int64)
    ijk -= ijk.min(axis=0)
    dims = ijk.max(axis=0) + 1
    keys = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    if float(np.prod(dims.astype(np.float64))) < 2.0 ** 42:  # by voxel, then distance to its centre
        q = np.minimum((d2 * ((1 << 20) / (0.75 * s * s))).astype(np.int64), (1 << 20) - 1)
        order = np.argsort(keys * (1 << 20) + q)  # one int64 sort: 5x faster than lexsort
    else:
        order = np.lexsort((d2, keys))
    first = np.ones(n, bool)
    first[1:] = keys[order[1:]] != keys[order[:-1]]
    idx = order[first]
    return P[idx], tri_n[tri[idx]]


# --------------------------------------------------------------------------- visibility
def reference_viewpoints(points: np.ndarray, config: ReferenceConfig = _DEFAULT) -> np.ndarray:
    """Camera positions like the real acquisition, in the reference frame.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm
        The reference geometry; the viewpoints aim at its bounding-box centre.
    config : ReferenceConfig

    Returns
    -------
    viewpoints : ndarray, shape (n_views + top_view, 3), mm
        ``n_views`` positions at ``distance_mm`` from the centre and ``elevation_deg`` above the
        horizontal, evenly spaced in azimuth from 0 deg (+x), then the top view (+z) if asked.
    """
    P = np.asarray(points, dtype=np.float64)
    centre = 0.5 * (P.min(axis=0) + P.max(axis=0))
    el = np.deg2rad(config.elevation_deg)
    az = np.deg2rad(np.arange(config.n_views) * 360.0 / max(config.n_views, 1))
    eyes = [centre + config.distance_mm * np.array([np.cos(el) * np.cos(t), np.cos(el) * np.sin(t), np.sin(el)])
            for t in az]
    if config.top_view:
        eyes.append(centre + [0.0, 0.0, config.distance_mm])
    return np.array(eyes).reshape(-1, 3)


def visible_mask(points: np.ndarray, normals: np.ndarray, viewpoints: np.ndarray,
                 config: ReferenceConfig = _DEFAULT, *, outward: bool = False,
                 mesh: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which points the viewpoints see; orient normals outward.

    ``config.visibility`` picks the test: ``hpr``, hidden point removal (Katz et al. 2007,
    Open3D's implementation) on the points alone; ``raycast``, exact ray casting against
    ``mesh``.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm
    normals : ndarray, shape (N, 3)
        Unit normals, any sign (or outward, see ``outward``).
    viewpoints : ndarray, shape (K, 3), mm
    config : ReferenceConfig
        ``visibility``, ``hpr_radius_factor``, ``max_incidence_deg``.
    outward : bool
        The normals are known to point outward (a closed, consistently wound mesh): a viewpoint
        then sees only surfaces facing it (back-face culling: hidden point removal runs on the
        facing points only, which is faster and drops the points it lets through at
        silhouettes). Otherwise each normal's sign is voted by the viewpoints that see it.
    mesh : (vertices (V, 3), triangles (F, 3)), optional
        Needed for ``visibility="raycast"``.

    Returns
    -------
    visible : ndarray of bool, shape (N,)
        Seen from at least one viewpoint (and not only at grazing incidence).
    normals : ndarray, shape (N, 3)
        Outward: as given when ``outward``, else flipped toward the viewpoints that see each point
        (unchanged where none does).
    seen_by : ndarray of bool, shape (K, N)
        Which viewpoint sees which point.
    """
    import open3d as o3d

    P = np.asarray(points, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64).copy()
    eyes = np.asarray(viewpoints, dtype=np.float64).reshape(-1, 3)
    cos_max = np.cos(np.deg2rad(config.max_incidence_deg))
    seen_by = np.zeros((len(eyes), len(P)), bool)
    vote = np.zeros(len(P))
    scene = None
    if config.visibility == "raycast":
        if mesh is None:
            raise ValueError("visibility='raycast' needs the mesh")
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(np.asarray(mesh[0], np.float32), np.asarray(mesh[1], np.uint32))
    diameter = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))
    radius = config.hpr_radius_factor * diameter
    for k, eye in enumerate(eyes):
        ray = eye - P
        dist = np.linalg.norm(ray, axis=1)
        cos = np.einsum("ij,ij->i", N, ray) / dist
        cand = np.flatnonzero((cos > cos_max) if outward else (np.abs(cos) > cos_max))
        if len(cand) == 0:
            continue
        if scene is not None:
            u = -ray[cand] / dist[cand, None]
            rays = np.hstack([np.broadcast_to(eye, u.shape), u]).astype(np.float32)
            t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            idx = cand[np.abs(t - dist[cand]) < 0.05 + 1e-5 * dist[cand]]
        else:
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P[cand]))
            _, sub = pcd.hidden_point_removal(eye, radius)
            idx = cand[np.asarray(sub, dtype=np.int64)]
        seen_by[k, idx] = True
        vote[idx] += cos[idx]
    if not outward:
        N[vote < 0] *= -1.0
    return seen_by.any(axis=0), N, seen_by


# --------------------------------------------------------------------------- cache
def default_cache_dir() -> Path:
    """``$BATLOC_CACHE`` or ``$XDG_CACHE_HOME/batloc`` (``~/.cache/batloc``)."""
    env = os.environ.get("BATLOC_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "batloc"


def cache_key(arrays: tuple[np.ndarray, ...], config: ReferenceConfig, kind: str,
              extra: np.ndarray | None = None) -> str:
    """SHA-256 of the geometry's bytes, the configuration and the algorithm version (hex)."""
    h = hashlib.sha256()
    h.update(f"batloc-reference/{_CACHE_VERSION}/{kind}\n".encode())
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    if extra is not None:
        h.update(np.ascontiguousarray(extra, dtype=np.float64).tobytes())
    h.update(config.model_dump_json().encode())
    return h.hexdigest()


# --------------------------------------------------------------------------- build
def _from_mesh(V: np.ndarray, F: np.ndarray, config: ReferenceConfig) -> Cloud:
    P, N = sample_mesh(V, F, config)
    eyes = reference_viewpoints(V, config)
    if len(eyes) == 0:
        log.info("reference: no viewpoints configured; keeping all %d samples", len(P))
        return Cloud(P, N)
    sign = winding_is_outward(V, F)
    if sign:
        N = N * sign
    else:
        log.info("reference: the mesh is open or inconsistently wound; normals are oriented by the viewpoints")
    vis, N, _ = visible_mask(P, N, eyes, config, outward=bool(sign), mesh=(V, F))
    log.info("reference: %d samples at %.2f mm, %d (%.1f %%) visible from %d viewpoints",
             len(P), config.spacing_mm, int(vis.sum()), 100.0 * vis.mean(), len(eyes))
    return Cloud(P[vis], N[vis])


def build_reference(source, config: ReferenceConfig = _DEFAULT, cache_dir: str | Path | None = None, *,
                    object_to_camera: np.ndarray | None = None) -> Cloud:
    """The reference cloud of a module type.

    Parameters
    ----------
    source : (vertices (V, 3), triangles (F, 3)) tuple, Cloud, or path
        A CAD mesh (mm, reference frame); a scan of a good module (camera frame, mm); or a file
        read by :func:`batloc.io.read_reference_input` (a mesh, or a cloud without faces).
    config : ReferenceConfig
    cache_dir : str or Path, optional
        Where references are cached (one ``.ply`` per key); ``None`` disables the cache. See
        :func:`default_cache_dir` for the usual place.
    object_to_camera : ndarray, shape (4, 4), optional
        For a scanned reference: the turntable calibration, so the crop volume and table removal
        apply; without it the scan must be segmented already.

    Returns
    -------
    Cloud
        Points (N, 3) mm with unit OUTWARD normals (N, 3): in the reference frame for a mesh, in
        the scan's own (camera) frame for a scan.
    """
    if isinstance(source, (str, Path)):
        kind, data = read_reference_input(source)
    elif isinstance(source, Cloud):
        kind, data = "cloud", source
    elif isinstance(source, tuple) and len(source) == 2:
        kind, data = "mesh", source
    else:
        raise InputError(None, f"reference source must be a (V, F) mesh, a Cloud or a path, not "
                         f"{type(source).__name__}")
    if kind == "mesh":
        V, F = _check_mesh(*data)
        key = cache_key((V, F), config, "mesh")
    else:
        V = F = None
        key = cache_key((np.asarray(data.points, np.float64),), config, "cloud", object_to_camera)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"reference-{key[:24]}.ply"
        if path.exists():
            try:
                ref = read_cloud(path)
            except InputError as e:  # a damaged entry: rebuild it
                log.warning("reference cache entry %s unreadable (%s); rebuilding", path, e)
            else:
                if ref.normals is not None:
                    log.info("reference cache hit: %s", path)
                    return ref
    if kind == "mesh":
        ref = _from_mesh(V, F, config)
    else:
        res = preprocess_scan(data, object_to_camera, config.preprocess, merged=config.scan_is_merged)
        ref = Cloud(res.cloud.points, res.cloud.normals)
    if path is not None:
        write_cloud(path, ref)
        log.info("reference cached: %s", path)
    return ref
