"""Fine segmentation: DBSCAN on a voxel-downsampled copy, labels carried back to every point."""
from __future__ import annotations

import numpy as np

from ._dbscan import grid_dbscan
from ._neighbours import estimate_spacing
from ._voxel import voxel_downsample

__all__ = ["dbscan", "module_mask"]


def dbscan(points: np.ndarray, eps_mm: float, min_points: int) -> np.ndarray:
    """DBSCAN labels (Open3D's implementation), -1 for noise.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm
    eps_mm : float
        Neighbourhood radius.
    min_points : int
        Points (itself included) within ``eps_mm`` that make a core point.

    Returns
    -------
    labels : ndarray, shape (N,), int
    """
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    return np.asarray(pcd.cluster_dbscan(float(eps_mm), int(min_points), print_progress=False), dtype=np.int64)


def module_mask(points: np.ndarray, voxel_mm: float, eps_mm: float, min_points: int,
                keep_min_fraction: float = 1.0) -> tuple[np.ndarray, int]:
    """Keep the module: the largest DBSCAN cluster (and any at least ``keep_min_fraction`` of it).

    DBSCAN is :func:`._dbscan.grid_dbscan` (Open3D's labels, in ~60 % of its time on these
    clouds; :func:`dbscan` is Open3D's, kept as its reference in the tests).

    DBSCAN runs on the centroids of ``voxel_mm`` voxels (a density-homogenised copy, so eps
    and min_points do not depend on how many views overlap); each point takes its voxel's label
    and clusters are sized by their points. For sparse clouds (coarse captures) eps grows to
    3 x the centroids' median spacing so that a surface stays one cluster.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm
    voxel_mm, eps_mm : float
    min_points : int
    keep_min_fraction : float in (0, 1]

    Returns
    -------
    mask : ndarray of bool, shape (N,)
    n_clusters : int
        Clusters DBSCAN found (noise excluded).
    """
    if len(points) == 0:
        return np.zeros(0, bool), 0
    C, _, inv = voxel_downsample(points, voxel_mm)
    eps = max(eps_mm, 3.0 * estimate_spacing(C))
    lab = grid_dbscan(C, eps, min_points)[inv]
    n_clusters = int(lab.max()) + 1
    if n_clusters == 0:
        return np.zeros(len(points), bool), 0
    sizes = np.bincount(lab[lab >= 0], minlength=n_clusters)
    keep = np.flatnonzero(sizes >= keep_min_fraction * sizes.max())
    return np.isin(lab, keep), n_clusters
