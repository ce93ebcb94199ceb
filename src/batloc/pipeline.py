"""The whole localization: acquisition -> coarse (TEASER++) -> fine (BCPD++) -> frames -> gates.

:func:`localize` is the one-call entry point. Its stages are plain functions over the
building blocks in :mod:`batloc.acquisition`, :mod:`batloc.registration.coarse` and
:mod:`batloc.registration.fine`, so each can be run alone. No file I/O happens here: the CLI
reads the inputs and writes the outputs.

Step 4 (frames, ``../shared/SPEC.md``)::

    p_camera = T_reference_to_camera(coarse + fine) p_reference
    p_object = object_to_camera^-1 p_camera                   (camera at table angle 0)
    p_robot  = camera_to_robot @ object_to_camera @ Rz(table_angle) @ p_object
"""
from __future__ import annotations

import logging
import time
from typing import Callable

import numpy as np

from .config import PipelineConfig, resolve_config
from .errors import InputError
from .gates import GateInputs, evaluate_gates
from .io import Calibration, Cloud, SupportPoints, ViewSet
from .result import LocalizationResult, LocalizedPoints
from .transforms import apply, make_transform, rot_z
from .uncertainty import calibrated_sigma

log = logging.getLogger(__name__)

__all__ = ["localize", "acquire", "to_frames", "check_points_on_reference", "warm_up", "StageCallback"]

#: Called with a stage name when the stage starts ("preprocessing", "coarse_registration", ...).
StageCallback = Callable[[str], None]


def _noop(_: str) -> None:
    pass


def acquire(scan: Cloud | None, views, calibration: Calibration | None, config: PipelineConfig,
            on_stage: StageCallback = _noop):
    """Step 2: preprocess and merge ``views`` (or filter a single ``scan``) into one camera-frame cloud.

    Returns
    -------
    cloud : Cloud
        Camera frame at table angle 0, normals toward the camera.
    timings : dict
        ``preprocessing`` and ``merging`` seconds.
    info : dict
        Point counts per stage.
    """
    from .acquisition import Merger, preprocess_scan

    o2c = None if calibration is None else calibration.object_to_camera
    if views is not None:
        if o2c is None:
            raise InputError(None, "merging views needs object_to_camera in the calibration file "
                             "(run `batloc calibrate turntable`)")
        on_stage("preprocessing")
        merger = Merger(o2c, config=config.preprocess)
        items = views if not isinstance(views, ViewSet) else iter(views)
        for angle, cloud in items:
            merger.add_view(cloud, angle)
        on_stage("merging")
        res = merger.finish()
    else:
        on_stage("preprocessing")
        res = preprocess_scan(scan, object_to_camera=o2c, config=config.preprocess)
    t = res.timings_s
    return res.cloud, {"preprocessing": t["preprocessing"], "merging": t["merging"]}, \
        {"n_points": dict(res.n_points), "timings_parts_s": {k: v for k, v in t.items()
                                                             if k not in ("preprocessing", "merging")},
         "time_left_after_last_view_s": res.time_left_after_last_view_s}


def warm_up() -> float:
    """Compile and load every numba kernel of the pipeline by running its stages on a tiny
    synthetic box (the first call after a fresh install compiles them, ~10 s; later processes
    load them from the on-disk cache in well under a second). Call it once at start-up, before
    the turntable turns, so the first module's stage timings are not inflated. Returns seconds."""
    from .acquisition._fast import warm_up as acquisition_warm_up
    from .registration.coarse import coarse_register
    from .registration.fine import FineConfig, fine_register
    from .registration.teaser import warm_up as teaser_warm_up

    t0 = time.perf_counter()
    acquisition_warm_up()
    teaser_warm_up()
    rng = np.random.default_rng(0)
    size = np.array([120.0, 60.0, 80.0])
    axis = rng.integers(0, 3, 3000)
    P = rng.uniform(-0.5, 0.5, (3000, 3)) * size
    side = rng.choice([-0.5, 0.5], 3000)
    P[np.arange(3000), axis] = side * size[axis]
    N = np.zeros_like(P)
    N[np.arange(3000), axis] = np.sign(side)
    P[:300, 2] += 8.0 * (P[:300, 0] > 0)  # a step, so the box has features
    ref = Cloud(P, N)
    T = make_transform(rot_z(20.0)[:3, :3], [5.0, -3.0, 600.0])
    scan = Cloud(apply(T, P), N @ T[:3, :3].T)
    coarse_register(ref, scan, up_camera=np.array([0.0, 0.0, 1.0]))
    fine_register(apply(T, P), scan.points, apply(T, P[:5]), FineConfig(n_points=400),
                  reference_normals=N @ T[:3, :3].T, scan_normals=scan.normals)
    return time.perf_counter() - t0


def to_frames(ids, reference_xyz, camera_xyz, sigma_mm, calibration: Calibration | None,
              table_angle_deg: float = 0.0) -> LocalizedPoints:
    """Step 4: camera-frame support points into the object and robot frames (where calibrated)."""
    obj = rob = None
    if calibration is not None and calibration.object_to_camera is not None:
        o2c = calibration.object_to_camera
        obj = apply(np.linalg.inv(o2c), camera_xyz)
        if calibration.camera_to_robot is not None:
            rob = apply(calibration.camera_to_robot @ o2c @ rot_z(table_angle_deg), obj)
    elif calibration is not None and calibration.camera_to_robot is not None:
        if table_angle_deg != 0.0:
            raise InputError(None, "--table-angle needs object_to_camera in the calibration file")
        rob = apply(calibration.camera_to_robot, camera_xyz)
    return LocalizedPoints(tuple(ids), np.asarray(reference_xyz, float), np.asarray(camera_xyz, float),
                           np.asarray(sigma_mm, float), obj, rob)


def check_points_on_reference(points: SupportPoints, reference, max_offset_mm: float, path=None) -> None:
    """Raise :class:`InputError` when support points lie far off the reference surface
    (wrong file, wrong frame or wrong units).

    ``reference`` is the CAD mesh ``(V, F)`` (distance to its surface) or a :class:`Cloud`
    (distance to its nearest point; a hidden-point-removed reference lacks occluded areas, so
    check against the mesh where there is one).
    """
    if isinstance(reference, Cloud):
        from scipy.spatial import cKDTree

        d, _ = cKDTree(reference.points).query(points.xyz, k=1)
    else:
        import open3d as o3d

        V, F = reference
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(np.asarray(V, np.float32)), o3d.core.Tensor(np.asarray(F, np.uint32)))
        d = scene.compute_distance(o3d.core.Tensor(np.asarray(points.xyz, np.float32))).numpy()
    bad = np.flatnonzero(d > max_offset_mm)
    if len(bad):
        names = ", ".join(points.ids[i] for i in bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise InputError(path, f"support point(s) {names} lie up to {d[bad].max():.1f} mm off the reference "
                         f"surface (limit {max_offset_mm} mm): wrong reference, frame or units?")


def fit_quality(model: np.ndarray, scan: Cloud, scan_tree, gates) -> dict:
    """How well a fitted model (M, 3) explains a scan, independent of the scan's density.

    ``fit_residual_mm``: median point-to-plane distance of model points to their nearest scan
    point (plain distance where the scan has no normals); ``coverage``: fraction of model points
    with a scan point within ``near`` (point-to-plane) and not farther than the sampling allows;
    ``scan_explained``: the same, from the scan to the model; ``seen_radius_mm``: the radius the
    unseen-region gate uses (``gates.seen_radius_mm``, widened to 2.5 scan spacings for sparse scans).
    """
    from scipy.spatial import cKDTree

    S = scan.points
    sub = S[:: max(1, len(S) // 5000)]
    scan_spacing = float(np.median(scan_tree.query(sub, k=2)[0][:, 1]))
    model_tree = cKDTree(model)
    model_spacing = float(np.median(model_tree.query(model[:: max(1, len(model) // 5000)], k=2)[0][:, 1]))
    near = gates.near_mm
    d, j = scan_tree.query(model, k=1)
    if scan.normals is not None:
        r = np.abs(np.einsum("ij,ij->i", model - S[j], scan.normals[j]))
    else:
        r = d
    lateral_ok = d <= max(near, 2.0 * scan_spacing)
    coverage = float(np.mean((r <= near) & lateral_ok))
    q = S[:: max(1, len(S) // 20000)]
    nq = None if scan.normals is None else scan.normals[:: max(1, len(S) // 20000)]
    d2, k = model_tree.query(q, k=1)
    r2 = d2 if nq is None else np.abs(np.einsum("ij,ij->i", q - model[k], nq))
    explained = float(np.mean((r2 <= near) & (d2 <= max(near, 2.0 * model_spacing))))
    return {"fit_residual_mm": float(np.median(r)), "coverage": coverage, "scan_explained": explained,
            "scan_spacing_mm": scan_spacing, "model_spacing_mm": model_spacing,
            "seen_radius_mm": max(gates.seen_radius_mm, 2.5 * scan_spacing)}


def localize(reference: Cloud, points: SupportPoints, *, scan: Cloud | None = None, views=None,
             calibration: Calibration | None = None, config: PipelineConfig | str | None = None,
             table_angle_deg: float = 0.0, on_stage: StageCallback = _noop) -> LocalizationResult:
    """Locate the support points on the scanned module.

    Parameters
    ----------
    reference : Cloud
        Reference model (from :func:`batloc.reference.build_reference`), reference frame, mm,
        outward normals.
    points : SupportPoints
        Planned support points, reference frame.
    scan : Cloud, optional
        One camera-frame cloud at table angle 0 (a capture, or already merged).
    views : ViewSet or iterable of (angle_deg, Cloud), optional
        Turntable captures; exactly one of ``scan``/``views``.
    calibration : Calibration, optional
        ``object_to_camera`` (needed for views and the object frame) and ``camera_to_robot``.
    config : PipelineConfig or preset name, optional
        Default: preset ``B``.
    table_angle_deg : float
        The table angle at which the robot works (degrees); sets the robot frame coordinates.
    on_stage : callable, optional
        Progress hook, called with each stage's name as it starts.

    Returns
    -------
    LocalizationResult
        ``status`` is ``"rejected"`` when a quality gate trips (see :mod:`batloc.gates`); the
        function itself does not raise for a rejection.
    """
    from scipy.spatial import cKDTree

    from .registration.coarse import coarse_register
    from .registration.fine import fine_register
    from .registration.lateral import remove_sideways_sliding
    from .registration.stack import refine_along_stack

    cfg = resolve_config(config)
    if (scan is None) == (views is None):
        raise InputError(None, "give exactly one of a scan or a views folder")
    t_start = time.perf_counter()
    cloud, timings, counts = acquire(scan, views, calibration, cfg, on_stage)
    if len(cloud) < 100:
        raise InputError(None, f"only {len(cloud)} scan points survived preprocessing: nothing to register "
                         "(check the crop volume and the calibration)")

    on_stage("coarse_registration")
    t0 = time.perf_counter()
    up = None
    if calibration is not None and calibration.object_to_camera is not None:
        up = calibration.object_to_camera[:3, 2].copy()
    coarse = coarse_register(reference, cloud, config=cfg.coarse, up_camera=up)
    timings["coarse_registration"] = time.perf_counter() - t0
    T = np.asarray(coarse.reference_to_camera)

    ref_cam = apply(T, reference.points)
    sp_rigid = apply(T, points.xyz)
    scan_tree = cKDTree(cloud.points)
    stack_axis = T[:3, :3] @ np.asarray(cfg.coarse.reference_up, float)  # camera frame
    stack_axis /= np.linalg.norm(stack_axis)

    t0 = time.perf_counter()
    if cfg.stages == "full":
        on_stage("fine_registration")
        ref_n = None if reference.normals is None else reference.normals @ T[:3, :3].T
        fine = fine_register(ref_cam, cloud.points, sp_rigid, config=cfg.fine,
                             reference_normals=ref_n, scan_normals=cloud.normals)
        sp_cam = np.asarray(fine.query_deformed)
        sigma = np.asarray(fine.query_sigma_mm)
        model = np.asarray(fine.source_deformed)
        fine_info = {"fine_iterations": int(getattr(fine, "n_iter", 0))}
        if ref_n is not None and (cfg.stack.enabled or cfg.lateral.enabled):
            # a model subset before and after the deformation, for the two corrections below
            m = len(ref_cam)
            sub = np.sort(np.random.default_rng(cfg.stack.seed).choice(m, cfg.stack.max_model_points,
                                                                       replace=False)) \
                if m > cfg.stack.max_model_points else np.arange(m)
            moved = fine.deformation.transform(ref_cam[sub])
            if cfg.stack.enabled and cloud.normals is not None:
                stack = refine_along_stack(moved, ref_n[sub], cloud.points, cloud.normals, stack_axis, sp_cam,
                                           cfg.stack, scan_tree)
                sp_cam = stack.apply(sp_cam)
                model = stack.apply(model)
                moved = stack.apply(moved)
                sigma = np.sqrt(sigma ** 2 + stack.query_std ** 2 + stack.query_misfit ** 2)
                fine_info.update(stack_max_shift_mm=float(np.max(np.abs(stack.shift))),
                                 stack_correspondences=stack.n_correspondences)
            if cfg.lateral.enabled:
                # normals from the points file where given, else from the nearest reference point
                nq = (points.normals @ T[:3, :3].T if points.normals is not None
                      else ref_n[cKDTree(ref_cam).query(sp_rigid)[1]])
                lat = remove_sideways_sliding(sp_rigid, sp_cam, nq, stack_axis, ref_cam[sub], moved)
                sp_cam = lat.points
                fine_info["max_sideways_removed_mm"] = float(lat.removed_mm.max()) if len(lat.removed_mm) else 0.0
    else:
        sp_cam, model = sp_rigid, ref_cam
        fine_info = {}
    timings["fine_registration"] = time.perf_counter() - t0

    # ---- quality measures
    fq = fit_quality(model, cloud, scan_tree, cfg.gates)
    fit_residual, coverage, explained = fq["fit_residual_mm"], fq["coverage"], fq["scan_explained"]
    seen = np.array([len(ix) for ix in scan_tree.query_ball_point(sp_cam, fq["seen_radius_mm"])])
    if cfg.stages == "rigid":  # no deformation model: the rigid fit's RMS is the honest error bar
        sigma_post = np.full(len(points), float(coarse.fit_rmse_mm))
        sigma = sigma_post
    else:
        sigma_post = sigma
        sigma = calibrated_sigma(sigma_post, seen, cfg.uncertainty)
    dvec = sp_cam - sp_rigid
    disp = np.linalg.norm(dvec, axis=1)
    lateral = np.linalg.norm(dvec - np.outer(dvec @ stack_axis, stack_axis), axis=1)
    cert = getattr(coarse, "certificate", None)
    gq = GateInputs(
        rigid_valid=bool(coarse.valid),
        rigid_inliers=int(coarse.n_inliers),
        rigid_inlier_ratio=float(coarse.inlier_ratio),
        certified=None if cert is None else bool(getattr(cert, "certified", False)),
        flip_margin=getattr(coarse, "flip_margin", None),
        rigid_rmse_mm=float(coarse.fit_rmse_mm),
        fit_residual_mm=fit_residual,
        coverage=coverage,
        scan_explained=explained,
        displacement_mm=disp,
        lateral_displacement_mm=lateral,
        sigma_mm=sigma,
        seen_points=seen,
        ids=points.ids,
    )
    report = evaluate_gates(gq, cfg.gates)
    timings["total"] = time.perf_counter() - t_start

    localized = to_frames(points.ids, points.xyz, sp_cam, sigma, calibration, table_angle_deg)
    quality = {
        "rigid_inliers": gq.rigid_inliers,
        "rigid_inlier_ratio": gq.rigid_inlier_ratio,
        "rigid_correspondences": int(coarse.n_correspondences),
        "max_clique_size": int(getattr(coarse, "max_clique_size", 0)),
        "certified": gq.certified,
        "flip_margin": gq.flip_margin,
        "rigid_rmse_mm": gq.rigid_rmse_mm,
        "fit_residual_mm": fit_residual,
        "coverage": coverage,
        "scan_explained": explained,
        "scan_points": int(len(cloud)),
        "scan_spacing_mm": fq["scan_spacing_mm"],
        "seen_radius_mm": fq["seen_radius_mm"],
        "max_displacement_mm": float(disp.max()) if len(disp) else 0.0,
        "max_lateral_displacement_mm": float(lateral.max()) if len(lateral) else 0.0,
        "max_sigma_mm": float(np.max(sigma)) if len(sigma) else 0.0,
        "per_point": [{"id": pid, "displacement_mm": float(disp[i]), "seen_points": int(seen[i]),
                       "sigma_posterior_mm": float(sigma_post[i])}
                      for i, pid in enumerate(points.ids)],
        "gates": report.checks,
        "acquisition": counts,
        **fine_info,
    }
    return LocalizationResult(
        status="ok" if report.ok else "rejected",
        reasons=report.reasons,
        preset=cfg.name,
        points=localized,
        reference_to_camera=T,
        quality=quality,
        timings_s=timings,
        parameters=cfg.model_dump(mode="json"),
        table_angle_deg=float(table_angle_deg),
        extras={"scan": cloud, "model_deformed": model, "reference_camera": ref_cam, "coarse": coarse,
                "gate_inputs": gq},
    )
