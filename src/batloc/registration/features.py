"""Local features for coarse registration: voxel downsampling, normals, FPFH, and matching.

FPFH (Rusu et al. 2009) via Open3D; correspondences by nearest neighbour in the 33-D
feature space through a KD-tree (``scipy.spatial.cKDTree``), with an optional mutual
(cross-check) filter, top-k candidates and a cap on the number kept.

Normals are re-estimated on the downsampled cloud and, by default, oriented away from the
cloud's centroid: the reference (a CAD sampling) and the scan (merged from views all round
the object) then get the same, outward, orientation, which FPFH's signed angles need.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..errors import InputError
from ..types import Cloud

log = logging.getLogger(__name__)

__all__ = ["FeatureConfig", "Features", "Correspondences", "compute_features", "match_features"]


class FeatureConfig(BaseModel):
    """Settings of :func:`compute_features` and :func:`match_features`.

    Each field's meaning and unit is its ``Field(description=...)``; lengths are in mm, or in
    voxels of ``voxel_mm`` where the name ends in ``_factor``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    voxel_mm: float = Field(8.0, gt=0.0, description="voxel size of the downsampling (mm)")
    normal_radius_factor: float = Field(2.5, gt=0.0, description="normal estimation radius (voxels)")
    feature_radius_factor: float = Field(5.0, gt=0.0, description="FPFH support radius (voxels), large enough "
                                         "to see terminals and busbars")
    max_nn_normal: int = Field(30, ge=3, description="neighbour cap of the normal search (count)")
    max_nn_feature: int = Field(40, ge=3, description="neighbour cap of the FPFH search (count)")
    orient: Literal["centroid", "camera", "keep"] = Field(
        "centroid", description="normal orientation: away from the centroid, toward the camera origin, or as "
        "estimated")
    mutual: bool = Field(True, description="keep only pairs that are each other's nearest neighbours (within "
                         "top_k)")
    top_k: int = Field(1, ge=1, description="candidates per source point (count)")
    max_correspondences: int = Field(1500, ge=3, description="cap on the pairs kept, smallest feature distance "
                                     "first (count)")
    knn_eps: float = Field(1.0, ge=0.0, description="approximate KD-tree search (fraction): a returned neighbour "
                           "is within 1 + knn_eps times the true nearest distance; 0: exact (the default 1 was "
                           "2-3x faster than exact on the twin's FPFH with the same correspondence counts)")


@dataclass(frozen=True)
class Features:
    """A downsampled cloud with normals and FPFH descriptors.

    Attributes
    ----------
    points : ndarray, shape (M, 3), mm
    normals : ndarray, shape (M, 3), unit
    descriptors : ndarray, shape (M, 33)
    voxel_mm : float
    """

    points: np.ndarray
    normals: np.ndarray
    descriptors: np.ndarray
    voxel_mm: float

    def __len__(self) -> int:
        return len(self.points)


@dataclass(frozen=True)
class Correspondences:
    """Putative correspondences ``src.points[src_idx[k]] <-> dst.points[dst_idx[k]]``.

    Attributes
    ----------
    src_idx, dst_idx : ndarray of int64, shape (K,)
    distance : ndarray, shape (K,)
        Feature-space distance of each pair (ascending).
    """

    src_idx: np.ndarray
    dst_idx: np.ndarray
    distance: np.ndarray

    def __len__(self) -> int:
        return len(self.src_idx)


def _points_of(cloud) -> np.ndarray:
    p = cloud.points if isinstance(cloud, Cloud) else cloud
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise InputError(None, f"a cloud must be a non-empty (N, 3) array, got shape {p.shape}")
    return p


def compute_features(cloud: Cloud | np.ndarray, config: FeatureConfig | None = None) -> Features:
    """Downsample a cloud, estimate normals and compute FPFH descriptors.

    Parameters
    ----------
    cloud : Cloud or ndarray, shape (N, 3), mm
    config : FeatureConfig, optional

    Returns
    -------
    Features
        ``M`` points (one per occupied voxel) with unit normals and 33-D descriptors.
    """
    import open3d as o3d

    cfg = config if config is not None else FeatureConfig()
    p = _points_of(cloud)
    v = cfg.voxel_mm
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    down = pcd.voxel_down_sample(v)
    if len(down.points) < 10:
        raise InputError(None, f"only {len(down.points)} points remain after {v} mm voxels; "
                               "use a smaller voxel_mm (is the cloud in mm?)")
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=cfg.normal_radius_factor * v, max_nn=cfg.max_nn_normal))
    pts = np.asarray(down.points)
    nrm = np.asarray(down.normals)
    if cfg.orient == "centroid":
        flip = np.einsum("ij,ij->i", nrm, pts - pts.mean(axis=0)) < 0
        nrm[flip] *= -1
        down.normals = o3d.utility.Vector3dVector(nrm)
    elif cfg.orient == "camera":
        down.orient_normals_towards_camera_location(np.zeros(3))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.feature_radius_factor * v,
                                                   max_nn=cfg.max_nn_feature))
    desc = np.ascontiguousarray(np.asarray(fpfh.data).T)
    return Features(np.asarray(down.points).copy(), np.asarray(down.normals).copy(), desc, v)


def match_features(src: Features, dst: Features, config: FeatureConfig | None = None
                   ) -> Correspondences:
    """Correspondences by nearest neighbour in FPFH space.

    Parameters
    ----------
    src, dst : Features
    config : FeatureConfig, optional
        ``top_k`` candidates per source descriptor; with ``mutual`` a pair is kept only when
        the source is also among the ``top_k`` nearest of the destination; at most
        ``max_correspondences`` pairs (smallest feature distance first).

    Returns
    -------
    Correspondences
    """
    from scipy.spatial import cKDTree

    from .._threads import kd_query

    cfg = config if config is not None else FeatureConfig()
    k = min(cfg.top_k, len(dst), len(src))
    tree_d = cKDTree(dst.descriptors)
    dist, j = kd_query(tree_d, src.descriptors, k, eps=cfg.knn_eps)
    dist = dist.reshape(len(src), k)
    j = j.reshape(len(src), k)
    i = np.repeat(np.arange(len(src)), k)
    j = j.ravel()
    dist = dist.ravel()
    if cfg.mutual:
        tree_s = cKDTree(src.descriptors)
        _, back = kd_query(tree_s, dst.descriptors, k, eps=cfg.knn_eps)
        back = back.reshape(len(dst), k)
        ok = (back[j] == i[:, None]).any(axis=1)
        i, j, dist = i[ok], j[ok], dist[ok]
    order = np.argsort(dist, kind="stable")[: cfg.max_correspondences]
    return Correspondences(i[order].astype(np.int64), j[order].astype(np.int64), dist[order])
