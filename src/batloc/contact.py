"""What holds the module: a known fixture, and contact that nobody declared.

A real cell clamps the module (base block or pallet, clamp jaws, posts) and the clamp touches
it. Two things follow, both handled here:

- **A known fixture** (``batloc localize --fixture``, a mesh in the object frame that turns with
  the table): :func:`fixture_in_camera` places it in the merged scan's frame,
  :func:`points_near_mesh` finds the scan points on it (removed before anything else), and
  :func:`hidden_by_mesh` the reference points it hides from every view (expected unseen, so
  the coverage and visibility checks discount them).
- **Undeclared contact**: :func:`find_contact` finds the scan regions that touch the fitted
  model but that it does not explain (a jaw gripping an end plate, a block under the module).
  They are kept out of the non-rigid fit, and the support points near them carry the doubt in
  their uncertainty (:func:`contact_sigma`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from ._raycast import mesh_distance, mesh_scene
from ._threads import kd_query, kd_tree
from .transforms import apply, rot_z

__all__ = ["ContactConfig", "ContactRegions", "contact_term", "fixture_in_camera", "view_centres", "points_near_mesh",
           "hidden_by_mesh", "find_contact", "contact_sigma"]


class ContactConfig(BaseModel):
    """Fixture and contact handling (mm)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    fixture_margin_mm: float = Field(2.0, gt=0, description="scan points this close to the given fixture are "
                                     "the fixture's (mm)")
    hidden_contact_mm: float = Field(4.0, gt=0, description="reference points this close to the given fixture (mm) "
                                     "(after the rigid pose, which a swollen stack leaves a few mm off at its ends) "
                                     "are in contact with it: expected unseen")
    detect: bool = Field(True, description="look for scan regions touching the model that it does not explain")
    unexplained_mm: float = Field(3.0, gt=0, description="a scan point farther than this from the fitted model is "
                                  "unexplained (mm)")
    touch_mm: float = Field(6.0, gt=0, description="an unexplained region touches the model when some of its "
                            "points are this close to it (mm)")
    min_region_points: int = Field(40, ge=1, description="fewest scan points of a contact region (count)")
    min_region_fraction: float = Field(0.003, ge=0, description="... and at least this fraction of the scan (fraction)")
    cluster_mm: float = Field(4.0, gt=0, description="DBSCAN radius that groups unexplained points into regions (mm)")
    dilate_mm: float = Field(4.0, ge=0, description="scan points this close to a contact region (mm) are left out of "
                             "the non-rigid fit too (where the clamp meets the module)")
    sigma_mm: float = Field(1.0, ge=0, description="uncertainty added to a support point at a contact region (mm), "
                            "falling linearly to 0 at sigma_radius_mm")
    sigma_radius_mm: float = Field(15.0, gt=0, description="reach of the contact term (mm)")
    max_fraction: float = Field(0.35, gt=0, le=1, description="a module whose contact regions exceed this "
                                "fraction of the scan (fraction) is rejected: that is not a clamp, it is something the "
                                "reference does not have")


@dataclass(frozen=True)
class ContactRegions:
    """Scan regions that touch the model but are not on it (camera frame, mm).

    Attributes
    ----------
    removed : ndarray of bool, shape (N,)
        Scan points left out of the non-rigid fit (regions and their dilation).
    points : ndarray, shape (C, 3)
        The regions' points.
    n_regions : int
    fraction : float
        ``points`` as a fraction of the scan.
    """

    removed: np.ndarray
    points: np.ndarray
    n_regions: int
    fraction: float

    @classmethod
    def none(cls, n: int) -> ContactRegions:
        return cls(np.zeros(n, bool), np.zeros((0, 3)), 0, 0.0)


def fixture_in_camera(vertices: np.ndarray, triangles: np.ndarray, object_to_camera: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The fixture mesh (object frame) in the camera frame at table angle 0."""
    return apply(np.asarray(object_to_camera, float), np.asarray(vertices, float)), np.asarray(triangles)


def view_centres(object_to_camera: np.ndarray, angles_deg) -> np.ndarray:
    """Camera centres of the views at ``angles_deg``, in the camera frame at table angle 0 (K, 3).

    The view at angle θ sees ``p_cam = o2c Rz(θ) p_obj``; its centre (the origin of its camera
    frame) is at ``o2c Rz(-θ) o2c^-1 0`` in the angle-0 frame.
    """
    o2c = np.asarray(object_to_camera, float)
    c_obj = np.linalg.inv(o2c)[:3, 3]
    return np.array([apply(o2c @ rot_z(-float(a)), c_obj[None])[0] for a in angles_deg]).reshape(-1, 3)


def points_near_mesh(points: np.ndarray, mesh: tuple[np.ndarray, np.ndarray], margin_mm: float) -> np.ndarray:
    """Which points lie within ``margin_mm`` of the mesh surface (bool (N,))."""
    return mesh_distance(points, mesh) < margin_mm


def hidden_by_mesh(points: np.ndarray, normals: np.ndarray, eyes: np.ndarray, mesh: tuple[np.ndarray, np.ndarray],
                   contact_mm: float = 1.5) -> np.ndarray:
    """Points that the mesh (a fixture) hides from every view that faces them, or that touch it.

    Parameters
    ----------
    points, normals : ndarray, shape (M, 3)
        Camera frame, outward normals.
    eyes : ndarray, shape (K, 3)
        View centres (:func:`view_centres`).
    mesh : (vertices, triangles)
        The fixture in the camera frame.
    contact_mm : float
        Points this close to the fixture count as hidden (in contact).

    Returns
    -------
    ndarray of bool, shape (M,)
        True where no view that faces the point has a clear line of sight past the fixture (a
        point that no view faces is not the fixture's doing: False).
    """
    import open3d as o3d

    P = np.asarray(points, float)
    N = np.asarray(normals, float)
    if len(P) == 0:
        return np.zeros(0, bool)
    scene = mesh_scene(*mesh)
    facing_any = np.zeros(len(P), bool)
    clear_any = np.zeros(len(P), bool)
    for e in np.asarray(eyes, float).reshape(-1, 3):
        ray = e - P
        dist = np.linalg.norm(ray, axis=1)
        u = ray / dist[:, None]
        facing = np.einsum("ij,ij->i", N, u) > 0.087  # within 85 degrees of the normal
        if not facing.any():
            continue
        idx = np.flatnonzero(facing)
        rays = np.hstack([P[idx] + 0.2 * u[idx], u[idx]]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        facing_any[idx] = True
        clear_any[idx[~(t < dist[idx] - 0.2)]] = True
    return (facing_any & ~clear_any) | (mesh_distance(P, mesh, scene) < contact_mm)


def find_contact(scan, model: np.ndarray, config: ContactConfig, *,
                 exclude: np.ndarray | None = None) -> ContactRegions:
    """Scan regions that touch the fitted model but that it does not explain.

    Parameters
    ----------
    scan : Cloud
        Camera frame, normals toward the camera (or None).
    model : ndarray, shape (M, 3)
        The fitted (deformed) model.
    config : ContactConfig
    exclude : ndarray of bool, shape (N,), optional
        Scan points already accounted for (a given fixture's).

    Returns
    -------
    ContactRegions
        Unexplained points (farther than ``unexplained_mm`` from the model) grouped by DBSCAN
        (``cluster_mm``); a group is a contact region when it has ``min_region_points`` and
        ``min_region_fraction`` of the scan and comes within ``touch_mm`` of the model (groups
        that do not touch were removed by the acquisition's clustering already, or are clutter
        the scan-explained gate is for).
    """
    import open3d as o3d

    S = np.asarray(scan.points, float)
    n = len(S)
    if not config.detect or n == 0:
        return ContactRegions.none(n)
    d, _ = kd_query(kd_tree(model), S, 1, 4 * config.touch_mm)
    un = d > config.unexplained_mm
    if exclude is not None:
        un &= ~exclude
    idx = np.flatnonzero(un)
    need = max(config.min_region_points, int(np.ceil(config.min_region_fraction * n)))
    if len(idx) < need:
        return ContactRegions.none(n)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(S[idx]))
    labels = np.asarray(pcd.cluster_dbscan(eps=config.cluster_mm, min_points=4))
    keep = np.zeros(len(idx), bool)
    n_regions = 0
    for lab in np.unique(labels[labels >= 0]):
        m = labels == lab
        if m.sum() >= need and float(np.min(d[idx[m]])) <= config.touch_mm:
            keep |= m
            n_regions += 1
    if not n_regions:
        return ContactRegions.none(n)
    pts = S[idx[keep]]
    removed = np.zeros(n, bool)
    removed[idx[keep]] = True
    if config.dilate_mm > 0:
        # every scan point within dilate_mm of a region point (of at most 20,000 drawn evenly):
        # the nearest one over a tree of those points, not a ball query per region point (the
        # same points, 0.49 -> 0.09 s for 19,500 region points in a 155,000-point scan)
        seeds = pts[:: max(1, len(pts) // 20000)]
        dd, _ = kd_query(kd_tree(seeds), S, 1, config.dilate_mm * (1.0 + 1e-12))
        removed |= dd <= config.dilate_mm
    return ContactRegions(removed, pts, n_regions, float(len(pts) / n))


def contact_sigma(points: np.ndarray, regions: ContactRegions, config: ContactConfig) -> tuple[np.ndarray, np.ndarray]:
    """The contact term of each support point's uncertainty and its distance to the nearest
    contact region (mm; inf without regions)."""
    P = np.asarray(points, float)
    if len(regions.points) == 0 or len(P) == 0:
        return np.zeros(len(P)), np.full(len(P), np.inf)
    d, _ = cKDTree(regions.points).query(P, k=1)
    return contact_term(d, config), d


def contact_term(distance_mm: np.ndarray, config: ContactConfig) -> np.ndarray:
    """The contact term (mm, per coordinate) of points ``distance_mm`` (shape (K,), inf: no region)
    from the nearest contact region: ``sigma_mm`` at the region, falling linearly to 0 at
    ``sigma_radius_mm``."""
    d = np.asarray(distance_mm, float)
    return config.sigma_mm * np.clip(1.0 - d / config.sigma_radius_mm, 0.0, 1.0)
