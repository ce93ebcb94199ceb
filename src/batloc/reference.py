"""Step 1: the reference cloud of a module type, from its CAD mesh or from a scan of a good module.

From a mesh (:func:`sample_mesh`, :func:`visible_mask`): area-weighted uniform sampling, thinned
to one sample per voxel of the chosen spacing (or Open3D's Poisson-disk sampling); hidden point
removal (Katz, Tal and Basri 2007, Open3D's implementation; or exact ray casting) from viewpoints placed like the
real acquisition (``n_views`` turntable views of a camera at ``distance_mm`` and
``elevation_deg``, plus one from the top); the union of the visible points is kept, with the
triangles' normals oriented outward (toward the viewpoints that see them).

From a scan (a :class:`~batloc.io.Cloud` in the camera frame): the same preprocessing as
step 2 (:func:`batloc.acquisition.preprocess_scan`); the cloud stays in its own frame.

The reference frame is arbitrary (CAD comes in its export frame): :func:`build_reference`
returns a :class:`ReferenceModel`, the union of what the turntable cameras see under each of
the reference's resting orientations (:func:`batloc.placement.resting_candidates`), with one
visibility mask per orientation, so the pipeline can search them and then fit only what the
found placement shows; and the stack axis (:func:`batloc.placement.find_stack_axis`).

References are cached per module type: the key hashes the mesh (or cloud) bytes and the
configuration; ``cache_dir`` holds one ``.ply`` and one ``.npz`` (masks, placements) per key.
"""
from __future__ import annotations

import hashlib
import logging
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ._raycast import mesh_scene
from .acquisition import PreprocessConfig, preprocess_scan
from .errors import InputError
from .io import MIN_EXTENT_MM, Cloud, atomic_path, read_cloud, read_reference_input, write_cloud
from .placement import PlacementConfig, RestingCandidate, StackAxes, find_stack_axes, resting_candidates
from .transforms import grid_keys, unit, unit_vector

log = logging.getLogger(__name__)

__all__ = ["ReferenceConfig", "ReferenceModel", "build_reference", "as_reference_model", "surface_lookup",
           "sample_mesh",
           "winding_is_outward", "reference_viewpoints",
           "visible_mask",
           "default_cache_dir", "cache_key"]

#: Bump when the algorithm changes so that old cache entries are not reused.
_CACHE_VERSION = "4"  # 4: samples of a mesh wound inward no longer dropped as touching


class ReferenceConfig(BaseModel):
    """How a reference cloud is made (lengths in mm, angles in degrees).

    The viewpoints are placed around each resting orientation's up direction (the reference
    frame's axes mean nothing), aimed at the centre of the mesh's bounding box.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    spacing_mm: float = Field(1.0, gt=0, description="point spacing of the sampled reference (mm)")
    sampling: Literal["voxel", "poisson"] = Field(
        "voxel", description="voxel: area-weighted samples thinned to one per voxel of spacing_mm (fast); "
        "poisson: Open3D's Poisson-disk sampling (slower)")
    oversample: float = Field(3.0, ge=1, description="random samples per spacing_mm^2 of area before thinning (count)")
    seed: int = Field(0, description="sampling seed (the reference is deterministic)")
    n_views: int = Field(8, ge=0, description="turntable views around the module (count)")
    distance_mm: float = Field(700.0, gt=0, description="camera distance from the module centre (mm)")
    elevation_deg: float = Field(30.0, ge=-90, le=90, description="camera elevation above the horizontal (degrees)")
    top_view: bool = Field(True, description="add a viewpoint straight above the module")
    visibility: Literal["hpr", "raycast"] = Field(
        "raycast", description="raycast: exact ray casting against the mesh (4x faster than hpr, which "
        "matters with one visibility pass per resting orientation); hpr: hidden point removal (Katz et al. "
        "2007) on the samples (a reference without a mesh always uses it)")
    hpr_radius_factor: float = Field(1000.0, gt=0, description="Katz spherical-flip radius (x the cloud diameter) "
                                     "(1000: precision 0.99, recall 0.96 against ray casting on the twin)")
    max_incidence_deg: float = Field(85.0, gt=0, le=90, description="drop points seen only at grazing "
                                     "angles above this (degrees): a camera gets no return there")
    placement: PlacementConfig = Field(default_factory=PlacementConfig,
                                       description="resting orientations searched, or the up/stack axes given")
    preprocess: PreprocessConfig = Field(default_factory=PreprocessConfig,
                                         description="filters for a scanned reference (step 2's)")
    scan_is_merged: bool = Field(True, description="a scanned reference is views merged all around "
                                 "(normals away from the axis), not one capture (normals toward the camera)")


_DEFAULT = ReferenceConfig()


@dataclass(frozen=True)
class ReferenceModel(Cloud):
    """A module type's reference, ready for any placement (reference frame, mm).

    A :class:`~batloc.io.Cloud` (``points`` (N, 3), outward unit ``normals`` (N, 3)): the union of
    the samples seen under any resting orientation, plus what the pipeline needs to find and
    use the placement.

    Attributes
    ----------
    candidates : tuple of RestingCandidate
        Resting orientations (reference up directions), most probable first.
    visible : ndarray of bool, shape (K, N)
        ``visible[k]``: the points the turntable cameras see when ``candidates[k].up`` is up.
    stack_axis : ndarray, shape (3,)
        The cell stack's direction (found from the geometry, or given).
    stack_periodicity : float
        Its repetition score (NaN when given).
    source : {"found", "given"}
        Whether the placement (up direction) was given in the configuration.
    kind : {"mesh", "cloud"}
    surface : ndarray, shape (S, 3) or None
        Samples of the whole surface, hidden faces included (at most 60,000; a mesh's), for
        checking that support points lie on the module (:func:`batloc.pipeline.check_points_on_reference`).
    lattice_axis : ndarray, shape (3,) or None
        Cells in a holder repeat across the stack too: that second direction (unit, across
        ``stack_axis``), along which the fine stage's corrections also run; None for a stack.
    """

    candidates: tuple = ()
    visible: np.ndarray | None = None
    stack_axis: np.ndarray | None = None
    stack_periodicity: float = float("nan")
    source: str = "found"
    kind: str = "mesh"
    surface: np.ndarray | None = None
    lattice_axis: np.ndarray | None = None

    @cached_property
    def tree(self):
        """A KD-tree over ``points``, built once per model (the pipeline's lookups share it)."""
        from scipy.spatial import cKDTree

        return cKDTree(self.points)

    @cached_property
    def stack_span(self) -> tuple[float, float]:
        """(lowest, highest) position of ``points`` along the unit ``stack_axis`` (mm), computed
        once per model: the stack's length scales the displacement gate, its middle the coarse
        stage's allowance for a grown stack's features."""
        s = np.asarray(self.points, float) @ unit(np.asarray(self.stack_axis, float))
        return float(s.min()), float(s.max())

    @cached_property
    def surface_lookup(self):
        """(KD-tree over ``points`` and ``surface``, their median spacing in mm), built once per
        model: :func:`batloc.pipeline.check_points_on_reference` checks every job's points with it."""
        return surface_lookup(self.points, self.surface)

    @cached_property
    def projection_cloud(self):
        """:func:`batloc.engagement.projection_cloud` of this model, computed once (the milling
        paths of every job are projected onto it)."""
        from .engagement import projection_cloud

        return projection_cloud(self.points, self.normals, self.surface)

    def memo(self, key: str, make):
        """``make()``, computed on the first call for ``key`` and kept with this model: what other
        modules derive from the model alone (the deformed check's reference trees,
        :func:`batloc.registration.decide.telling_pairs`), built once per model, not per job."""
        kept = self.__dict__.setdefault("_memo", {})
        if key not in kept:
            kept[key] = make()
        return kept[key]

    def candidate_cloud(self, k: int) -> Cloud:
        """The points seen under resting orientation ``k``."""
        return self.subset(self.visible[k])


def _stack_axis(P: np.ndarray, N: np.ndarray, candidates, config: ReferenceConfig,
                mesh: tuple[np.ndarray, np.ndarray] | None = None) -> StackAxes:
    """The configured stack axis, or the one found, and a lattice's second direction: on the
    mesh's exact triangles where there is a mesh (independent of the sampling), else on the samples."""
    given = config.placement.stack_axis
    axis = None if given is None else unit_vector(given, "stack_axis")
    ups = np.array([c.up for c in candidates])
    if mesh is not None:
        from .placement import mesh_surface_elements

        C, Nt, A = mesh_surface_elements(*mesh)
        return find_stack_axes(C, Nt, ups, weights=A, spacing_mm=0.5, axis=axis)
    return find_stack_axes(P, N, ups, spacing_mm=config.spacing_mm, axis=axis)


def surface_lookup(points: np.ndarray, surface: np.ndarray | None):
    """A KD-tree over ``points`` (and ``surface``, the hidden faces' samples, where given) and the
    median spacing of its samples (mm)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points if surface is None else np.vstack([points, surface]))
    sub = tree.data[:: max(1, len(tree.data) // 2000)]
    return tree, float(np.median(tree.query(sub, k=2)[0][:, 1]))


def as_reference_model(cloud: Cloud, config: ReferenceConfig = _DEFAULT) -> ReferenceModel:
    """A plain reference cloud (already what the cameras see) as a :class:`ReferenceModel`:
    resting orientations from its convex hull, every point visible under each."""
    if isinstance(cloud, ReferenceModel):
        return cloud
    if cloud.normals is None:
        raise InputError(None, "a reference cloud needs normals (build it with batloc.reference.build_reference)")
    cands = resting_candidates(cloud.points, config.placement)
    ax = _stack_axis(cloud.points, cloud.normals, cands, config)
    return ReferenceModel(cloud.points, cloud.normals, cloud.colors, cands,
                          np.ones((len(cands), len(cloud)), bool), ax.axis, ax.score,
                          "given" if config.placement.reference_up is not None else "found", "cloud",
                          lattice_axis=ax.lattice_axis)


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


def sample_mesh(vertices: np.ndarray, triangles: np.ndarray, config: ReferenceConfig = _DEFAULT, *,
                drop_touching: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Uniform samples of a triangle mesh with their triangles' (unoriented) unit normals.

    Parameters
    ----------
    vertices : ndarray, shape (V, 3), mm
    triangles : ndarray, shape (F, 3), int
    config : ReferenceConfig
        ``spacing_mm``, ``sampling``, ``oversample``, ``seed``.
    drop_touching : {0, 1, -1}
        With the winding's sign (+1 outward, -1 inward; :func:`winding_is_outward`; 0: off):
        drop the samples on faces that lie on or inside another part before thinning (voxel
        sampling only), so a hidden face (a terminal under its busbar) cannot take a voxel's one
        sample from the visible face next to it.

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
    if drop_touching:
        keep = ~_touching_faces(V, F, P, drop_touching * tri_n[tri], drop_touching)
        P, tri = P[keep], tri[keep]
        n = len(P)
    # one sample per voxel and facing (the normal's dominant signed axis: the two faces of a
    # plate thinner than a voxel, a busbar's front and back, each keep theirs): the one nearest
    # the voxel centre
    ijk = np.floor(P / s)
    d2 = np.sum((P - (ijk + 0.5) * s) ** 2, axis=1)
    _, keys, dims = grid_keys(ijk.astype(np.int64))
    tn = tri_n[tri]
    dom = np.argmax(np.abs(tn), axis=1)
    facing = 2 * dom + (tn[np.arange(n), dom] > 0)
    keys = keys * 6 + facing
    if 6.0 * float(np.prod(dims.astype(np.float64))) < 2.0 ** 42:  # by voxel, then distance to its centre
        q = np.minimum((d2 * ((1 << 20) / (0.75 * s * s))).astype(np.int64), (1 << 20) - 1)
        order = np.argsort(keys * (1 << 20) + q)  # one int64 sort: 5x faster than lexsort
    else:
        order = np.lexsort((d2, keys))
    first = np.ones(n, bool)
    first[1:] = keys[order[1:]] != keys[order[:-1]]
    idx = order[first]
    return P[idx], tri_n[tri[idx]]


# --------------------------------------------------------------------------- visibility
def reference_viewpoints(points: np.ndarray, config: ReferenceConfig = _DEFAULT,
                         up: np.ndarray | None = None) -> np.ndarray:
    """Camera positions like the real acquisition, in the reference frame.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm
        The reference geometry; the viewpoints aim at its bounding-box centre.
    config : ReferenceConfig
    up : ndarray, shape (3,), optional
        The reference direction that points up on the table (default +z).

    Returns
    -------
    viewpoints : ndarray, shape (n_views + top_view, 3), mm
        ``n_views`` positions at ``distance_mm`` from the centre and ``elevation_deg`` above the
        horizontal (the plane normal to ``up``), evenly spaced in azimuth, then the top view (along
        ``up``) if asked.
    """
    P = np.asarray(points, dtype=np.float64)
    centre = 0.5 * (P.min(axis=0) + P.max(axis=0))
    z = np.array([0.0, 0.0, 1.0]) if up is None else unit(up)
    x = np.cross([0.0, 1.0, 0.0] if abs(z[1]) < 0.9 else [1.0, 0.0, 0.0], z)
    x = unit(x)
    y = np.cross(z, x)
    if up is None:
        x, y = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    el = np.deg2rad(config.elevation_deg)
    az = np.deg2rad(np.arange(config.n_views) * 360.0 / max(config.n_views, 1))
    eyes = [centre + config.distance_mm * (np.cos(el) * (np.cos(t) * x + np.sin(t) * y) + np.sin(el) * z)
            for t in az]
    if config.top_view:
        eyes.append(centre + config.distance_mm * z)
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
        scene = mesh_scene(*mesh)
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
            idx = cand[np.abs(t - dist[cand]) < 0.2 + 1e-4 * dist[cand]]  # float32 rays: ~0.05 mm at 700 mm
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
def _touching_faces(V: np.ndarray, F: np.ndarray, P: np.ndarray, N: np.ndarray, sign: int = 1) -> np.ndarray:
    """Samples on faces that lie on or inside another part (a cell's face on its neighbour's, a
    terminal's front under its busbar); ``N`` are outward normals, ``sign`` the winding's
    (:func:`winding_is_outward`: -1 when the triangles' own normals point inward). Just outside
    such a face is inside the other part, so a ray from there along the normal first meets a
    surface from behind (the other part's far side, its outward normal along the ray). No camera
    sees these faces. (Ray-parity inside tests fail on meshes of touching parts; the first hit's
    side does not.) Until the seventeenth session the hit side came from the winding alone: on a
    mesh wound inward (a CAD export's choice) every sample whose outward ray met another part was
    dropped, and a twin module's welds came out with sigma 0.8 mm instead of 0.3 mm."""
    import open3d as o3d

    scene = mesh_scene(V, F)
    out = np.zeros(len(P), bool)
    for a in range(0, len(P), 1_000_000):
        p, n = P[a:a + 1_000_000], N[a:a + 1_000_000]
        hit = scene.cast_rays(o3d.core.Tensor(np.hstack([p + 0.02 * n, n]).astype(np.float32)))
        t = hit["t_hit"].numpy()
        back = sign * np.einsum("ij,ij->i", hit["primitive_normals"].numpy(), n) > 0.0
        out[a:a + 1_000_000] = np.isfinite(t) & back
    return out


def _from_mesh(V: np.ndarray, F: np.ndarray, config: ReferenceConfig) -> ReferenceModel:
    sign = winding_is_outward(V, F)
    P, N = sample_mesh(V, F, config, drop_touching=sign)
    cands = resting_candidates(V, config.placement)
    source = "given" if config.placement.reference_up is not None else "found"
    if sign:
        N = N * sign
    else:
        log.info("reference: the mesh is open or inconsistently wound; normals are oriented by the viewpoints")
    if config.n_views == 0 and not config.top_view:
        log.info("reference: no viewpoints configured; keeping all %d samples", len(P))
        ax = _stack_axis(P, N, cands, config, (V, F))
        return ReferenceModel(P, N, None, cands, np.ones((len(cands), len(P)), bool), ax.axis, ax.score, source,
                              "mesh", P[:: max(1, len(P) // 60000)], lattice_axis=ax.lattice_axis)
    masks = []
    vote = np.zeros(len(P))
    for c in cands:
        eyes = reference_viewpoints(V, config, up=c.up)
        vis, Nk, _ = visible_mask(P, N, eyes, config, outward=bool(sign), mesh=(V, F))
        masks.append(vis)
        if not sign:  # each orientation votes on the sign of the normals it sees
            vote += np.where(vis, np.einsum("ij,ij->i", Nk, N), 0.0)
    if not sign:
        N = np.where((vote < 0)[:, None], -N, N)
    masks = np.array(masks)
    union = masks.any(axis=0)
    log.info("reference: %d samples at %.2f mm, %d (%.1f %%) visible under %d resting orientations",
             len(P), config.spacing_mm, int(union.sum()), 100.0 * union.mean(), len(cands))
    surface = P[:: max(1, len(P) // 60000)]
    P, N, masks = P[union], N[union], masks[:, union]
    ax = _stack_axis(P, N, cands, config, (V, F))
    return ReferenceModel(P, N, None, cands, masks, ax.axis, ax.score, source, "mesh", surface,
                          lattice_axis=ax.lattice_axis)


def _write_model_cache(path: Path, ref: ReferenceModel) -> None:
    write_cloud(path, ref)
    with atomic_path(path.with_suffix(".npz")) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, visible=ref.visible, ups=np.array([c.up for c in ref.candidates]),
                                surface=np.zeros((0, 3)) if ref.surface is None else ref.surface,
                                probs=np.array([c.probability for c in ref.candidates]),
                                stack_axis=ref.stack_axis, stack_periodicity=ref.stack_periodicity,
                                lattice_axis=np.zeros(0) if ref.lattice_axis is None else ref.lattice_axis,
                                source=ref.source, kind=ref.kind)


def _read_model_cache(path: Path) -> ReferenceModel | None:
    side = path.with_suffix(".npz")
    if not (path.exists() and side.exists()):
        return None
    try:
        cloud = read_cloud(path)
        with np.load(side) as z:
            cands = tuple(RestingCandidate(u, float(p)) for u, p in zip(z["ups"], z["probs"]))
            ref = ReferenceModel(cloud.points, cloud.normals, None, cands, z["visible"].astype(bool),
                                 z["stack_axis"], float(z["stack_periodicity"]), str(z["source"]), str(z["kind"]),
                                 z["surface"] if len(z["surface"]) else None,
                                 lattice_axis=z["lattice_axis"] if len(z["lattice_axis"]) else None)
    except (InputError, OSError, KeyError, ValueError) as e:  # a damaged entry: rebuild it
        log.warning("reference cache entry %s unreadable (%s); rebuilding", path, e)
        return None
    if ref.normals is None or ref.visible.shape != (len(cands), len(ref)):
        return None
    return ref


def build_reference(source, config: ReferenceConfig = _DEFAULT, cache_dir: str | Path | None = None, *,
                    object_to_camera: np.ndarray | None = None) -> ReferenceModel:
    """The reference model of a module type.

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
    ReferenceModel
        A Cloud: points (N, 3) mm with unit OUTWARD normals (N, 3), in the reference frame for a
        mesh, in the scan's own (camera) frame for a scan; with the resting orientations, their
        visibility masks and the stack axis.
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
        ref = _read_model_cache(path)
        if ref is not None:
            log.info("reference cache hit: %s", path)
            return ref
    if kind == "mesh":
        ref = _from_mesh(V, F, config)
    else:
        res = preprocess_scan(data, object_to_camera, config.preprocess, merged=config.scan_is_merged)
        if object_to_camera is not None and config.placement.reference_up is None:
            # a scan of a good module on the turntable: its up is the table's axis
            config = config.model_copy(update={"placement": config.placement.model_copy(
                update={"reference_up": tuple(np.asarray(object_to_camera, float)[:3, 2])})})
        ref = as_reference_model(Cloud(res.cloud.points, res.cloud.normals), config)
    if path is not None:
        _write_model_cache(path, ref)
        log.info("reference cached: %s", path)
    return ref
