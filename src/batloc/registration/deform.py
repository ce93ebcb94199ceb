"""The deform stage: BCPD++, then the along-stack and sideways corrections, then the deformed
surface's normals at the support points.

:func:`fit_deformation` is what the README's accuracy figures are measured on; both
:func:`batloc.pipeline.localize` and :func:`batloc.registration.fine.fine_register` run it.
Each part is usable alone (:func:`batloc.registration._fine.bcpd_plus`,
:func:`batloc.registration.stack.refine_along_stack`,
:func:`batloc.registration.lateral.remove_sideways_sliding`). Its inputs are explicit (the
posed reference points and normals it deforms, the scan it fits), so a caller may pass a
cropped model or scan.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .._threads import kd_tree
from ..transforms import unit
from ..types import Cloud
from ._fine import FineConfig, FineResult, bcpd_plus
from .lateral import LateralConfig, LateralResult, remove_sideways_sliding
from .stack import StackConfig, StackResult, refine_along_stack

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
        The downsampled reference, deformed (for the quality measures); its rows in the input
        reference are ``fine.source_index``.
    fine : FineResult
        BCPD++ alone (before the corrections).
    deform : callable
        The fitted field (BCPD++ and the along-stack shift) applied to any camera-frame points
        of the posed reference, (K, 3) -> (K, 3).
    stack : StackResult or None
        The along-stack step (None when off, or without normals).
    lateral : LateralResult or None
        The sideways step (None when off, or without reference normals).
    timings_s : dict
        Seconds: ``bcpd_plus``, ``stack``, ``lateral``, ``normals``.
    lattice : StackResult or None
        The same step along a lattice's second direction (None for a stack of cells).
    sample_rows : ndarray of int, shape (S,)
        Rows of the posed reference the corrections worked on (empty without corrections) ...
    sample_deformed : ndarray, shape (S, 3)
        ... and where the whole field (``deform``) carries them: :meth:`deform_rows` reuses them.
    """

    points: np.ndarray
    normals: np.ndarray
    sigma_posterior_mm: np.ndarray
    model: np.ndarray
    fine: FineResult
    deform: Callable[[np.ndarray], np.ndarray]
    stack: StackResult | None = None
    lateral: LateralResult | None = None
    timings_s: dict = field(default_factory=dict)
    lattice: StackResult | None = None
    sample_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    sample_deformed: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    def deform_rows(self, ref_cam: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """``deform(ref_cam[rows])`` (len(rows), 3), with the rows the corrections sampled
        (``sample_rows``) taken from ``sample_deformed`` instead of computed again (the field is
        evaluated row by row: the same values). ``ref_cam``: the posed reference the fit deformed
        (M, 3), camera frame, mm."""
        rows = np.asarray(rows, np.int64)
        out = np.empty((len(rows), 3))
        at = np.full(len(ref_cam), -1, np.int64)
        at[self.sample_rows] = np.arange(len(self.sample_rows))
        k = at[rows]
        have = k >= 0
        out[have] = self.sample_deformed[k[have]]
        if not have.all():
            out[~have] = self.deform(ref_cam[rows[~have]])
        return out

    @property
    def info(self) -> dict:
        """What the result's ``quality`` reports of this step: ``fine_iterations``, the stack
        step's largest shift (mm) and correspondences, the largest sideways component removed (mm)."""
        out = {"fine_iterations": int(self.fine.n_iter)}
        if self.stack is not None:
            out.update(stack_max_shift_mm=float(np.max(np.abs(self.stack.shift))),
                       stack_correspondences=int(self.stack.n_correspondences))
        if self.lateral is not None:
            removed = self.lateral.removed_mm
            out["max_sideways_removed_mm"] = float(removed.max()) if len(removed) else 0.0
        return out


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

    Examples
    --------
    A face tilted 45 degrees, stretched twice along z, tilts toward the xy plane:

    >>> n = deformed_normals(lambda X: X * [1.0, 1.0, 2.0], np.zeros((1, 3)), np.array([[0.0, 1.0, 1.0]]) / 2 ** 0.5)
    >>> np.round(n, 3) + 0.0
    array([[0.   , 0.894, 0.447]])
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
    return unit(out)


def fit_deformation(ref_cam: np.ndarray, ref_normals_cam: np.ndarray | None, scan: Cloud, points_rigid: np.ndarray,
                    point_normals_cam: np.ndarray, stack_axis_cam: np.ndarray | None, *, fine: FineConfig,
                    stack: StackConfig, lateral: LateralConfig, scan_tree: cKDTree | None = None,
                    init: DeformationFit | None = None, init_sigma_factor: float = 1.0,
                    fine_result: FineResult | None = None) -> DeformationFit:
    """BCPD++ and the corrections, from the rigidly placed reference to the scan.

    Parameters
    ----------
    ref_cam : ndarray, shape (M, 3)
        The reference after the coarse pose (camera frame, mm): the model it deforms.
    ref_normals_cam : ndarray, shape (M, 3) or None
        Its outward normals (None: estimated for BCPD++, no corrections).
    scan : Cloud
        The scan it fits (camera frame), normals toward the camera.
    points_rigid : ndarray, shape (K, 3)
        Support points after the coarse pose.
    point_normals_cam : ndarray, shape (K, 3)
        Their CAD normals after the coarse pose (outward).
    stack_axis_cam : ndarray, shape (3,) or (2, 3), or None
        The stack axis in the camera frame (None: no corrections); a second row: a lattice's
        second direction (cells in a holder), along which the along-stack step runs too (with
        ``StackConfig.for_lattice``); the sideways correction keeps only the stack axis free
        (a holder moves rigidly along its rows).
    fine, stack, lateral : FineConfig, StackConfig, LateralConfig
        The three steps' settings (a ``PipelineConfig``'s ``fine``, ``stack``, ``lateral``).
    scan_tree : cKDTree, optional
        Over ``scan.points``.
    init : DeformationFit, optional
        An earlier fit from the same posed reference (the streaming service's, on all views but
        the last): BCPD++ starts from its field and ``init_sigma_factor`` times its final
        sigma^2, the along-stack step from its shift (``fine`` then usually allows fewer loops).
    init_sigma_factor : float
    fine_result : FineResult, optional
        BCPD++'s result on these very inputs, computed before (a fit without the corrections:
        ``DeformationFit.fine``): only the corrections run, on top of it. The same fit as
        computing it again, since BCPD++ does not depend on the corrections' settings.

    Returns
    -------
    DeformationFit
    """
    t0 = time.perf_counter()
    tree = scan_tree if scan_tree is not None else kd_tree(scan.points)
    res_fine = fine_result if fine_result is not None else bcpd_plus(
        ref_cam, scan.points, points_rigid, config=fine, reference_normals=ref_normals_cam,
        scan_normals=scan.normals, init=None if init is None else init.fine, init_sigma_factor=init_sigma_factor,
        scan_tree=tree)
    timings = {"bcpd_plus": time.perf_counter() - t0}
    sp = np.asarray(res_fine.query_deformed)
    sigma = np.asarray(res_fine.query_sigma_mm)
    model = np.asarray(res_fine.source_deformed)
    res_stack = res_lattice = res_lat = None
    sub, moved = np.zeros(0, np.int64), np.zeros((0, 3))
    axes = None if stack_axis_cam is None else np.atleast_2d(np.asarray(stack_axis_cam, float))
    if ref_normals_cam is not None and axes is not None and (stack.enabled or lateral.enabled):
        # a model subset before and after the deformation, for the two corrections
        m = len(ref_cam)
        sub = np.sort(np.random.default_rng(stack.seed).choice(m, stack.max_model_points, replace=False)) \
            if m > stack.max_model_points else np.arange(m)
        moved = res_fine.deformation.transform(ref_cam[sub])
        if stack.enabled and scan.normals is not None:
            t0 = time.perf_counter()
            steps = []
            for k, a in enumerate(axes):
                earlier = None if init is None else (init.stack, init.lattice)[k]
                scfg = stack if k == 0 else stack.for_lattice()  # a holder does not breathe across its rows
                r = refine_along_stack(moved, ref_normals_cam[sub], scan.points, scan.normals, a, sp, scfg, tree,
                                       init=earlier)
                sp, model, moved = r.apply(sp), r.apply(model), r.apply(moved)
                # a lattice's second direction: its shift's own uncertainty only (the rows of one
                # column scatter about it by the first step's walk, not by the points' error)
                sigma = np.sqrt(sigma ** 2 + r.query_std ** 2 + (r.query_misfit ** 2 if k == 0 else 0.0))
                steps.append(r)
            res_stack, res_lattice = steps[0], (steps[1] if len(steps) > 1 else None)
            timings["stack"] = time.perf_counter() - t0
        if lateral.enabled:
            t0 = time.perf_counter()
            # along the stack only: a holder does not breathe across its rows either, so a lattice's
            # second direction keeps the rigid motion alone (BCPD++ sheared a holder along its
            # columns by 2.6 mm at one end: held-out campaign 1357, case 20)
            res_lat = remove_sideways_sliding(points_rigid, sp, point_normals_cam, axes[:1], ref_cam[sub], moved,
                                              ref_normals_cam[sub], lateral)
            sp = res_lat.points
            timings["lateral"] = time.perf_counter() - t0

    def field_map(X):
        Y = res_fine.deformation.transform(X)
        for r in (res_stack, res_lattice):
            Y = r.apply(Y) if r is not None else Y
        return Y

    t0 = time.perf_counter()
    normals = deformed_normals(field_map, points_rigid, point_normals_cam)
    timings["normals"] = time.perf_counter() - t0
    return DeformationFit(sp, normals, sigma, model, res_fine, field_map, res_stack, res_lat, timings, res_lattice,
                          np.asarray(sub, np.int64), moved)
