"""A small synthetic battery-module-like scene for the coarse registration tests.

Independent of batloc.sim: a box (300 x 100 x 144 mm, stack along +z) with cell terminals
and busbars on the +y side (so a 180 degree turn about z is *almost* a symmetry), sampled
twice with different seeds: once as the reference (reference frame) and once as a "scan"
(camera frame, bottom face unseen, 0.1 mm noise).
"""
from __future__ import annotations

import numpy as np


def module_mesh(n_cells: int = 12):
    import open3d as o3d

    W, H, cell, plate = 300.0, 100.0, 10.0, 12.0
    L = n_cells * cell + 2 * plate
    parts = []

    def box(lo, hi):
        lo = np.asarray(lo, float)
        hi = np.asarray(hi, float)
        b = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
        b.translate(lo)
        parts.append(b)

    box((-W / 2, -H / 2, 0.0), (W / 2, H / 2, L))                       # stack + end plates
    for k in range(n_cells):                                            # terminals (+y side)
        z0 = plate + k * cell + cell / 2 - 1.0
        for x in (-75.0, 75.0):
            box((x - 20, H / 2, z0), (x + 20, H / 2 + 12, z0 + 2))
    box((-75 - 15, H / 2 + 12, plate), (-75 + 15, H / 2 + 14, L - plate))  # busbars
    box((75 - 15, H / 2 + 12, plate), (75 + 15, H / 2 + 14, L / 2))
    box((W / 2, -H / 2 + 10, L / 2 - 10), (W / 2 + 8, -H / 2 + 30, L / 2 + 10))  # a lug on +x
    mesh = parts[0]
    for p in parts[1:]:
        mesh += p
    mesh.compute_triangle_normals()
    return mesh


def sample(mesh, n: int, seed: int, drop_bottom: bool, noise_mm: float, rng) -> np.ndarray:
    import open3d as o3d

    o3d.utility.random.seed(seed)
    p = np.asarray(mesh.sample_points_uniformly(n).points)
    if drop_bottom:
        p = p[p[:, 2] > 0.5]
    return p + rng.normal(scale=noise_mm, size=p.shape)


def upright_pose(rng, yaw_deg: float | None = None) -> np.ndarray:
    """reference_to_camera for a module upright on a table seen by a camera looking down ~40 deg."""
    from batloc.transforms import rot_z

    yaw = rng.uniform(0, 360) if yaw_deg is None else yaw_deg
    tilt = np.deg2rad(-130.0)  # object +z -> camera -y-ish (camera looking down onto the table)
    c, s = np.cos(tilt), np.sin(tilt)
    object_to_camera = np.array([[1, 0, 0, 0], [0, c, -s, 60.0], [0, s, c, 700.0], [0, 0, 0, 1.0]])
    ref_to_obj = rot_z(yaw)
    ref_to_obj[:3, 3] = rng.uniform(-5, 5, 3) * [1, 1, 0]
    return object_to_camera @ ref_to_obj, object_to_camera


def scene(rng, yaw_deg: float | None = None, n_ref: int = 60000, n_scan: int = 120000):
    """(reference (N,3) in the reference frame, scan (M,3) in the camera frame,
    reference_to_camera (4,4), up_camera (3,))."""
    mesh = module_mesh()
    ref = sample(mesh, n_ref, 1, False, 0.0, rng)
    T, o2c = upright_pose(rng, yaw_deg)
    scan_ref = sample(mesh, n_scan, 2, True, 0.1, rng)
    scan = scan_ref @ T[:3, :3].T + T[:3, 3]
    return ref, scan, T, o2c[:3, 2]
