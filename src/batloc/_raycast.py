"""Open3D ray casting on a triangle mesh: the one place a scene is built from ``(V, F)``."""
from __future__ import annotations

import numpy as np

__all__ = ["mesh_scene", "mesh_distance"]


def mesh_scene(vertices: np.ndarray, triangles: np.ndarray):
    """An ``open3d.t.geometry.RaycastingScene`` of the mesh (vertices (V, 3) mm, triangles (F, 3))."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    return scene


def mesh_distance(points: np.ndarray, mesh: tuple[np.ndarray, np.ndarray], scene=None) -> np.ndarray:
    """Unsigned distance (mm) of each point (N, 3) to the mesh surface, (N,)."""
    import open3d as o3d

    if len(points) == 0:
        return np.zeros(0)
    scene = mesh_scene(*mesh) if scene is None else scene
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()
