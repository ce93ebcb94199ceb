"""The whole non-rigid step: BCPD++, then the along-stack and sideways corrections, then the
deformed surface's normals at the support points.

:func:`fit_deformation` is what the README's accuracy figures are measured on; each part is
usable alone (:func:`batloc.registration.fine.fine_register`,
:func:`batloc.registration.stack.refine_along_stack`,
:func:`batloc.registration.lateral.remove_sideways_sliding`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["DeformationFit", "fit_deformation", "deformed_normals"]


@dataclass(frozen=True)
class DeformationFit:
    """Result of :func:`fit_deformation` (camera frame, mm); same fields whatever the settings.

    Attributes
    ----------
    points : ndarray, shape (K, 3)
        Support points on the deformed module.
    normals : ndarray, shape (K, 3)
        Outward unit normals of the deformed surface there.
    sigma_posterior_mm : ndarray, shape (K,)
        The registration's own standard deviation per coordinate (BCPD's posterior, the
        along-stack step's posterior and misfit combined); before calibration.
    model : ndarray, shape (M', 3)
        The downsampled reference, deformed (for the quality measures).
    fine : FineResult
    deform : callable
        The fitted field (BCPD++ and the along-stack shift) applied to any camera-frame points
        of the posed reference, (K, 3) -> (K, 3).
    info : dict
        Iterations, the stack step's largest shift and correspondences, the largest sideways
        component removed.
    """

    points: np.ndarray
    normals: np.ndarray
    sigma_posterior_mm: np.ndarray
    model: np.ndarray
    fine: object
    deform: object
    info: dict = field(default_factory=dict)


def deformed_normals(transform, points: np.ndarray, normals: np.ndarray, h_mm: float = 1.0) -> np.ndarray:
    """Normals carried by a deformation: ``n' ∝ J^-T n`` with the Jacobian ``J`` of ``transform``
    at each point by central differences.

    Parameters
    ----------
    transform : callable
        (K, 3) -> (K, 3), camera frame, mm.
    points, normals : ndarray, shape (K, 3)
        Points before the deformation and their unit normals.
    h_mm : float
        Difference step.

    Returns
    -------
    ndarray, shape (K, 3)
        Unit normals after the deformation (the input normal where ``J`` is singular).
    """
    P = np.asarray(points, float)
    K = len(P)
    if K == 0:
        return np.zeros((0, 3))
    offs = np.concatenate([np.eye(3) * h_mm, -np.eye(3) * h_mm])
    moved = np.asarray(transform((P[:, None, :] + offs[None]).reshape(-1, 3))).reshape(K, 6, 3)
    J = np.transpose((moved[:, :3] - moved[:, 3:]) / (2 * h_mm), (0, 2, 1))  # J[k, i, j] = d f_i / d x_j
    out = np.array(normals, float, copy=True)
    det = np.linalg.det(J)
    ok = np.abs(det) > 1e-6
    if ok.any():
        JinvT = np.transpose(np.linalg.inv(J[ok]), (0, 2, 1))
        out[ok] = np.einsum("kij,kj->ki", JinvT, out[ok])
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def fit_deformation(ref_cam: np.ndarray, ref_normals_cam: np.ndarray | None, scan, points_rigid: np.ndarray,
                    point_normals_cam: np.ndarray, stack_axis_cam: np.ndarray, cfg, scan_tree: cKDTree | None = None
                    ) -> DeformationFit:
    """BCPD++ and the corrections, from the rigidly placed reference to the scan.

    Parameters
    ----------
    ref_cam : ndarray, shape (M, 3)
        The reference after the coarse pose (camera frame, mm).
    ref_normals_cam : ndarray, shape (M, 3) or None
        Its outward normals.
    scan : Cloud
        The merged scan (camera frame), normals toward the camera.
    points_rigid : ndarray, shape (K, 3)
        Support points after the coarse pose.
    point_normals_cam : ndarray, shape (K, 3)
        Their CAD normals after the coarse pose (outward).
    stack_axis_cam : ndarray, shape (3,)
        The stack axis in the camera frame.
    cfg : PipelineConfig
        ``fine``, ``stack``, ``lateral``.
    scan_tree : cKDTree, optional
        Over ``scan.points``.

    Returns
    -------
    DeformationFit
    """
    from .registration.fine import fine_register
    from .registration.lateral import remove_sideways_sliding
    from .registration.stack import refine_along_stack

    tree = scan_tree if scan_tree is not None else cKDTree(scan.points)
    fine = fine_register(ref_cam, scan.points, points_rigid, config=cfg.fine,
                         reference_normals=ref_normals_cam, scan_normals=scan.normals)
    sp = np.asarray(fine.query_deformed)
    sigma = np.asarray(fine.query_sigma_mm)
    model = np.asarray(fine.source_deformed)
    info = {"fine_iterations": int(fine.n_iter)}
    stack = None
    if ref_normals_cam is not None and (cfg.stack.enabled or cfg.lateral.enabled):
        # a model subset before and after the deformation, for the two corrections
        m = len(ref_cam)
        sub = np.sort(np.random.default_rng(cfg.stack.seed).choice(m, cfg.stack.max_model_points, replace=False)) \
            if m > cfg.stack.max_model_points else np.arange(m)
        moved = fine.deformation.transform(ref_cam[sub])
        if cfg.stack.enabled and scan.normals is not None:
            stack = refine_along_stack(moved, ref_normals_cam[sub], scan.points, scan.normals, stack_axis_cam, sp,
                                       cfg.stack, tree)
            sp = stack.apply(sp)
            model = stack.apply(model)
            moved = stack.apply(moved)
            sigma = np.sqrt(sigma ** 2 + stack.query_std ** 2 + stack.query_misfit ** 2)
            info.update(stack_max_shift_mm=float(np.max(np.abs(stack.shift))),
                        stack_correspondences=int(stack.n_correspondences))
        if cfg.lateral.enabled:
            lat = remove_sideways_sliding(points_rigid, sp, point_normals_cam, stack_axis_cam, ref_cam[sub], moved,
                                          ref_normals_cam[sub], cfg.lateral)
            sp = lat.points
            info["max_sideways_removed_mm"] = float(lat.removed_mm.max()) if len(lat.removed_mm) else 0.0

    def field_map(X):
        Y = fine.deformation.transform(X)
        return stack.apply(Y) if stack is not None else Y

    normals = deformed_normals(field_map, points_rigid, point_normals_cam)
    return DeformationFit(sp, normals, sigma, model, fine, field_map, info)
