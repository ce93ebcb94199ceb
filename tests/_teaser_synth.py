"""Seeded synthetic correspondence problems (the protocol of teaser_reference/synthetic)."""
from __future__ import annotations

import numpy as np


def random_rotation(rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = rng.normal(size=4)
    return Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()


def bunny_mesh(shared_data):
    """The Stanford bunny mesh (Open3D); surface_points() normalises it."""
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(shared_data / "teaser_reference/repo/examples/example_data/"
                                      "bun_zipper_res3.ply"))
    return m


def surface_points(mesh, n: int, rng) -> np.ndarray:
    """n points uniform on the (normalised: bounding-box centre, largest side 1) mesh surface."""
    V = np.asarray(mesh.vertices)
    F = np.asarray(mesh.triangles)
    lo, hi = V.min(0), V.max(0)
    return mesh_surface_points((V - (lo + hi) / 2) / (hi - lo).max(), F, n, rng)


def mesh_surface_points(V: np.ndarray, F: np.ndarray, n: int, rng) -> np.ndarray:
    """n points uniform on the surface of the mesh (V (n, 3), F (m, 3)): area-weighted
    triangles, uniform barycentric coordinates."""
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    f = rng.choice(len(F), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    s = u + v > 1
    u[s], v[s] = 1 - u[s], 1 - v[s]
    t = tri[f]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def ball(rng, n: int, r: float) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * (r * rng.random(n) ** (1 / 3))[:, None]


def problem(src: np.ndarray, outlier_rate: float, rng, noise_bound: float = 0.01):
    """(src, dst, R, t, inlier_mask): inliers dst = R src + t + noise (|noise| <= noise_bound),
    outliers uniform in a unit ball around t."""
    n = len(src)
    R = random_rotation(rng)
    t = rng.uniform(-1, 1, 3)
    n_in = n - int(round(outlier_rate * n))
    mask = np.zeros(n, bool)
    mask[rng.choice(n, n_in, replace=False)] = True
    dst = src @ R.T + t + ball(rng, n, noise_bound)
    dst[~mask] = t + ball(rng, int((~mask).sum()), 1.0)
    return src, dst, R, t, mask
