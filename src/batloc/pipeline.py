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

import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree

from . import _threads
from ._threads import kd_tree
from .config import PipelineConfig, resolve_config
from .errors import InputError
from .gates import GateInputs, evaluate_gates
from .result import LocalizationResult, LocalizedPoints
from .transforms import Transform, apply, make_transform, orient, rot_z, unit, unit_vector
from .types import Calibration, Cloud, SupportPoints

if TYPE_CHECKING:
    from .contact import ContactRegions
    from .registration.decide import PosedReference
    from .registration.deform import DeformationFit

log = logging.getLogger(__name__)

__all__ = ["localize", "acquire", "to_frames", "check_points_on_reference", "warm_up", "warm_fitness", "StageCallback"]

#: Called with a stage name when the stage starts ("preprocessing", "coarse_registration", ...).
StageCallback = Callable[[str], None]


def _noop(_: str) -> None:
    pass


def acquire(scan: Cloud | None, views, calibration: Calibration | None, config: PipelineConfig,
            on_stage: StageCallback = _noop, merged=None):
    """Step 2: preprocess and merge ``views`` (or filter a single ``scan``) into one camera-frame cloud;
    or pass through ``merged``, a :class:`~batloc.acquisition.Merger`'s result that a service fed view
    by view as the table turned.

    Returns
    -------
    cloud : Cloud
        Camera frame at table angle 0, normals toward the camera.
    timings : dict
        ``preprocessing`` and ``merging`` seconds.
    info : dict
        Point counts per stage, part timings, the time left after the last view and ``view_gap_mm``
        (neighbouring views' misalignment, :func:`batloc.acquisition.view_gap`; None for one scan).
    """
    from .acquisition import Merger, preprocess_scan

    T_obj_to_cam = None if calibration is None else calibration.object_to_camera
    if merged is not None:
        res = merged
    elif views is not None:
        if T_obj_to_cam is None:
            raise InputError(None, "merging views needs object_to_camera in the calibration file "
                             "(run `batloc calibrate turntable`)")
        on_stage("preprocessing")
        merger = Merger(T_obj_to_cam, config=config.preprocess)
        for angle, cloud in views:
            merger.add_view(cloud, angle)
        on_stage("merging")
        res = merger.finish()
    else:
        on_stage("preprocessing")
        res = preprocess_scan(scan, object_to_camera=T_obj_to_cam, config=config.preprocess)
    t = res.timings_s
    gap = float(res.view_gap_mm) if np.isfinite(res.view_gap_mm) else None  # None: one scan (JSON has no NaN)
    return res.cloud, {"preprocessing": t["preprocessing"], "merging": t["merging"]}, \
        {"n_points": dict(res.n_points), "timings_parts_s": {k: v for k, v in t.items()
                                                             if k not in ("preprocessing", "merging")},
         "time_left_after_last_view_s": res.time_left_after_last_view_s, "view_gap_mm": gap}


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
    T_ref_to_cam = make_transform(rot_z(20.0)[:3, :3], [5.0, -3.0, 600.0])
    scan = Cloud(apply(T_ref_to_cam, P), apply(T_ref_to_cam, N, rotate_only=True))
    coarse_register(ref, scan, up_camera=np.array([0.0, 0.0, 1.0]),
                    placements=[(np.array([0.0, 0.0, 1.0]), np.ones(len(ref), bool))])
    # with a stack axis (the box's z), so the along-stack and sideways corrections' kernels load too
    fine_register(apply(T_ref_to_cam, P), scan.points, apply(T_ref_to_cam, P[:5]), FineConfig(n_points=400),
                  reference_normals=scan.normals, scan_normals=scan.normals,
                  stack_axis=apply(T_ref_to_cam, np.array([0.0, 0.0, 1.0]), rotate_only=True))
    return time.perf_counter() - t0


def to_frames(ids, reference_xyz, camera_xyz, sigma_mm, calibration: Calibration | None,
              table_angle_deg: float = 0.0, *, normals_camera: np.ndarray | None = None, status=(), reasons=(),
              paths=None) -> LocalizedPoints:
    """Step 4: camera-frame support points (and normals) into the object and robot frames (where calibrated)."""
    obj = rob = n_obj = n_rob = None
    # camera_xyz: the module as scanned (camera frame, table angle 0); the robot meets it at table_angle_deg
    T_cam_to_obj = T_scan_to_robot = None
    T_cam_to_robot = None if calibration is None or calibration.camera_to_robot is None \
        else Transform(calibration.camera_to_robot, "camera", "robot")
    if calibration is not None and calibration.object_to_camera is not None:
        T_obj_to_cam = calibration.object_to_camera
        T_cam_to_obj = Transform(np.linalg.inv(T_obj_to_cam), "camera", "object")
        if T_cam_to_robot is not None:
            # the table turned to table_angle_deg: the object frame turned with it, by Rz about the
            # axis, from where it stood at angle 0 ("table": the frame object_to_camera maps)
            T_obj_to_table = Transform(rot_z(table_angle_deg), "object", "table")
            T_table_to_cam = Transform(T_obj_to_cam, "table", "camera")
            T_scan_to_robot = T_cam_to_robot @ T_table_to_cam @ T_obj_to_table @ T_cam_to_obj
    elif T_cam_to_robot is not None:
        if table_angle_deg != 0.0:
            raise InputError(None, "--table-angle needs object_to_camera in the calibration file")
        T_scan_to_robot = T_cam_to_robot
    if T_cam_to_obj is not None:
        obj = T_cam_to_obj.apply(camera_xyz)
        n_obj = None if normals_camera is None else T_cam_to_obj.apply_vectors(normals_camera)
    if T_scan_to_robot is not None:
        rob = T_scan_to_robot.apply(camera_xyz)
        n_rob = None if normals_camera is None else T_scan_to_robot.apply_vectors(normals_camera)
    return LocalizedPoints(tuple(ids), np.asarray(reference_xyz, float), np.asarray(camera_xyz, float),
                           np.asarray(sigma_mm, float), obj, rob, tuple(status), tuple(reasons),
                           None if normals_camera is None else np.asarray(normals_camera, float), n_obj, n_rob,
                           None if paths is None else tuple(paths))


def check_points_on_reference(points: SupportPoints, reference, max_offset_mm: float, path=None) -> None:
    """Raise :class:`InputError` when support points lie far off the reference surface
    (wrong file, wrong frame or wrong units).

    ``reference`` is the CAD mesh ``(V, F)`` (distance to its surface) or a :class:`Cloud`
    (distance to its nearest point; a hidden-point-removed reference lacks occluded areas, so
    check against the mesh where there is one).
    """
    if isinstance(reference, Cloud):
        from .reference import ReferenceModel, surface_lookup

        # a ReferenceModel keeps its hidden faces for this, and builds the lookup once
        tree, spacing = (reference.surface_lookup if isinstance(reference, ReferenceModel)
                         else surface_lookup(reference.points, None))
        d, _ = tree.query(points.xyz, k=1)
        # a sampled surface has holes up to about two spacings (thin plates, hidden faces)
        max_offset_mm = max_offset_mm + 2.0 * spacing
    else:
        from ._raycast import mesh_distance

        d = mesh_distance(points.xyz, reference)
    bad = np.flatnonzero(d > max_offset_mm)
    if len(bad):
        names = ", ".join(points.ids[i] for i in bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise InputError(path, f"support point(s) {names} lie up to {d[bad].max():.1f} mm off the reference "
                         f"surface (limit {max_offset_mm} mm): wrong reference, frame or units?")


def _support_normals(points: SupportPoints, ref) -> np.ndarray:
    """Outward unit normals of the support points (reference frame): the points file's where it
    has them (signed to agree with the reference surface), else the nearest point's of ``ref``
    (a :class:`~batloc.reference.ReferenceModel`, whose KD-tree is built once)."""
    near = ref.normals[ref.tree.query(points.xyz, k=1)[1]]
    if points.normals is None:
        return near
    return orient(unit(points.normals), near)


def _follow(points: SupportPoints, point_normals, model, fitted: _Fitted, seen_and_sigma, calibration,
            table_angle_deg: float, cfg: PipelineConfig, rigid_sigma_mm: float):
    """The milling paths on the deformed surface (:func:`batloc.engagement.follow_paths`), each
    sample's sigma and status from the same calibration and gates as the support points'."""
    from .engagement import PathField, follow_paths
    from .reference import ReferenceModel

    if not points.paths or not any(points.paths):
        return ()
    gates = cfg.gates
    fit = fitted.fit

    def verdict(X, N, s_post):
        n_seen, s, _ = seen_and_sigma(X, s_post, N)
        status = np.where(n_seen < gates.min_seen_points, "unseen",
                          np.where(~(s <= gates.max_sigma_mm), "uncertain", "ok"))
        return s, status, n_seen

    def frames(X, N):
        loc = to_frames((), X, X, np.zeros(len(X)), calibration, table_angle_deg, normals_camera=N)
        return {"object": loc.object, "robot": loc.robot, "normal_object": loc.normal_object,
                "normal_robot": loc.normal_robot}

    field = PathField(
        np.asarray(model.points, float), np.asarray(model.normals, float), model.surface,
        point_normals, fitted.pose.T_ref_to_cam,
        None if fit is None else fit.deform,
        None if fit is None else (lambda X: fit.fine.deformation.transform(X, return_std=True)[1]),
        np.asarray(fitted.points_cam, float), np.asarray(fitted.normals_cam, float),
        np.asarray(fitted.sigma_post, float), verdict, frames, rigid_sigma_mm,
        model.projection_cloud if isinstance(model, ReferenceModel) else None)
    return follow_paths(points.ids, points.xyz, points.paths, field, gates)


def _check_placement_of_model(model, placement) -> None:
    """Refuse a ``placement`` (``cfg.reference.placement``) that a built reference model would
    silently override: a ``stack_axis`` other than the model's (the stages use the model's axis),
    or a ``reference_up`` other than the one the model was built with (its resting candidates).
    A direction the model was not given (``reference_up`` on a model that found its own) is used
    at localize time, and passes.

    Raises
    ------
    InputError
        Saying which direction differs and what to do.
    """
    def differs(a, b, sign_free: bool) -> bool:
        c = float(np.dot(unit_vector(a, "direction"), unit_vector(b, "direction")))
        return (abs(c) if sign_free else c) < np.cos(np.radians(0.01))

    def fmt(v) -> str:
        return ", ".join(f"{float(x):.3f}" for x in v)

    if placement.stack_axis is not None and differs(placement.stack_axis, model.stack_axis, True):
        raise InputError(None, f"reference.placement.stack_axis ({fmt(placement.stack_axis)}) differs from the "
                         f"reference model's ({fmt(model.stack_axis)}), which the stages use: build the "
                         "reference with this stack_axis")
    if placement.reference_up is not None and model.source == "given" \
            and differs(placement.reference_up, model.candidates[0].up, False):
        raise InputError(None, f"reference.placement.reference_up ({fmt(placement.reference_up)}) differs from the "
                         f"one the reference model was built with ({fmt(model.candidates[0].up)}), which the "
                         "stages use: build the reference with this reference_up, or without one")


def _placements(model, cfg: PipelineConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """The resting orientations to search: the model's, or the configured up direction alone."""
    given = cfg.reference.placement.reference_up
    if given is not None and model.source != "given":  # told at localize time, not when the model was built
        return [(unit_vector(given, "reference_up"), np.ones(len(model), bool))]
    return [(c.up, model.visible[k]) for k, c in enumerate(model.candidates)]


def _checked_reference(reference, points: SupportPoints, scan, views, merged, calibration, fixture,
                       cfg: PipelineConfig):
    """Step 1 in ``localize`` (the reference as a ``ReferenceModel``) and the input checks: one
    scan source, support points on the reference surface, a fixture only with a turntable."""
    from .reference import as_reference_model

    if sum(x is not None for x in (scan, views, merged)) != 1:
        raise InputError(None, "give exactly one of a scan, a views folder or merged views")
    model_ref = as_reference_model(reference, cfg.reference)
    _check_placement_of_model(model_ref, cfg.reference.placement)
    check_points_on_reference(points, model_ref, cfg.gates.max_point_offset_mm)
    if fixture is not None and (calibration is None or calibration.object_to_camera is None):
        raise InputError(None, "a fixture is given in the object frame: the calibration needs object_to_camera "
                         "(run `batloc calibrate turntable`)")
    return model_ref


@dataclass(frozen=True)
class _Scene:
    """Step 2's output as ``localize`` uses it: the scan to register (camera frame at table angle
    0, the fixture's points removed) and its KD-tree, the turntable calibration, the view angles
    (degrees), the fixture mesh in the camera frame, the stage timings (s, filled in as the
    stages run) and the point counts."""

    cloud: Cloud
    tree: cKDTree
    T_obj_to_cam: np.ndarray | None
    view_angles_deg: list
    fixture_cam: tuple | None
    n_on_fixture: int
    timings: dict
    counts: dict


def _acquire_scene(scan, views, merged, calibration, fixture, cfg: PipelineConfig, on_stage) -> _Scene:
    """Step 2 (:func:`acquire`), then the fixture's points out of the scan."""
    from .contact import fixture_in_camera, points_near_mesh

    views = None if views is None else list(views)
    cloud, timings, counts = acquire(scan, views, calibration, cfg, on_stage, merged=merged)
    if views is not None:
        angles = [float(a) for a, _ in views]
    elif merged is not None and merged.view_angles_deg:  # a Merger's result: the views it merged
        angles = list(merged.view_angles_deg)
    else:  # a merged scan: the turntable's usual 8 views, 45 degrees apart
        angles = list(np.arange(8) * 45.0)
    fix_cam, n_on_fixture = None, 0
    if fixture is not None:
        fix_cam = fixture_in_camera(fixture[0], fixture[1], calibration.object_to_camera)
        on_fix = points_near_mesh(cloud.points, fix_cam, cfg.contact.fixture_margin_mm)
        n_on_fixture = int(on_fix.sum())
        cloud = cloud.subset(~on_fix)
    if len(cloud) < 100:
        raise InputError(None, f"only {len(cloud)} scan points survived preprocessing: nothing to register "
                         "(check the crop volume and the calibration)")
    T_obj_to_cam = None if calibration is None else calibration.object_to_camera
    return _Scene(cloud, kd_tree(cloud.points), T_obj_to_cam, angles, fix_cam, n_on_fixture, timings, counts)


@dataclass(frozen=True)
class _Fitted:
    """Steps 3b-3c as ``localize`` uses them (camera frame, mm): the pose kept, its deform stage
    (None for ``stages = "rigid"``), the support points, their normals and posterior sigma
    (K,), the fitted model and which of its points a camera can see, what the fixture hides
    (model points, support points), the contact regions, the flip margin and the rival that won
    on the deformed models (None when not decided there)."""

    pose: PosedReference
    fit: DeformationFit | None
    points_cam: np.ndarray
    normals_cam: np.ndarray
    sigma_post: np.ndarray
    model: np.ndarray
    model_expected: np.ndarray
    hidden_model: np.ndarray
    hidden_pts: np.ndarray
    contact: ContactRegions
    flip_margin: float
    decided: str | None
    focus: dict | None = None  # --only: the focus region (quality.focus)
    agreed: frozenset = frozenset()  # slides of the pose along the stack whose fit gave the same answer
    spread: np.ndarray | None = None  # (K,) mm: how far apart those answers put each support point


def _agreed_slides(slides, slid_fits, fit, cfg) -> tuple[frozenset, np.ndarray | None]:
    """Which slides of the chosen pose along the stack (``slides``: ``(name, pose)`` each, and
    ``slid_fits``: their fits, made as the chosen pose's ``fit``) gave the same answer: every
    support point within ``cfg.slide_agree_mm`` (a ``CoarseConfig``) of the chosen fit's.
    Returns their names and, per support point, the largest distance between the answers (K,)
    (None when none agreed): the part of a point's uncertainty that where the rigid pose
    started leaves. Held-out campaign 4848, case 13 (a prismatic stack lying on its side, 18 mm
    longer than drawn): the rigid pose slid 18.5 mm along the stack fitted within 0.011 of the
    chosen one and refused the module; fitted in full, it ends up 0.84 mm (median) and at most
    1.05 mm from the chosen pose's answer."""
    names, spread = set(), None
    for (name, _), f in zip(slides, slid_fits):
        d = np.linalg.norm(np.asarray(f.points) - np.asarray(fit.points), axis=1)
        log.info("slide %s: support points %.2f mm (median), %.2f mm (max) from the chosen pose's", name,
                 float(np.median(d)) if len(d) else 0.0, float(d.max()) if len(d) else 0.0)
        if len(d) and np.all(d <= cfg.slide_agree_mm):
            names.add(name)
            spread = d if spread is None else np.maximum(spread, d)
    return frozenset(names), spread


def _closest_rival_about_up(coarse, fitted: _Fitted) -> bool:
    """Whether the closest rival that counts (not a slide that gave the same answer) is the pose
    turned about the up axis on the chosen face (--reference-up does not resolve it)."""
    if (fitted.decided or "chosen") != "chosen":
        return False
    rivals = [r for r in coarse.rivals if r.name not in fitted.agreed]
    return bool(rivals) and rivals[0].placement == coarse.placement


def _run_all(tasks: list[Callable], workers: int) -> list:
    """``[t() for t in tasks]``, on up to ``workers`` threads at once (BLAS on one thread each)."""
    if len(tasks) < 2 or workers < 2:
        return [t() for t in tasks]
    from concurrent.futures import ThreadPoolExecutor

    with _threads.blas_one_thread(), ThreadPoolExecutor(max_workers=min(workers, len(tasks)),
                                                        thread_name_prefix="batloc-fit") as ex:
        futures = [ex.submit(t) for t in tasks]
        return [f.result() for f in futures]


def _deform(pose: PosedReference, coarse, model_ref, places, points: SupportPoints, point_normals, scene: _Scene,
            cfg: PipelineConfig, on_stage, prior: _Fitted | None = None) -> tuple[_Fitted, _Scene]:
    """Steps 3b, 3c: the deform stage under the coarse pose; a near-symmetric pose decided on the
    deformed models; kept clear of whatever touches the module without being it (contact
    regions found, then a refit without them); what the fixture hides under the pose kept.
    Under ``--only`` (``focus.only``) the fine stage works on the focus region: the pose and the
    scene returned are the region's (:func:`batloc.focus.focus_fine_stage`).

    ``prior`` (a fit from fewer views under this very pose, ``localize(warm_start=)``): BCPD++
    and the along-stack step start from its fit, and its decision between near-symmetric poses
    (winner and margin) is kept; contact regions are found again on this scan."""
    from .contact import ContactRegions, find_contact, hidden_by_mesh, view_centres
    from .registration.decide import PosedReference, decide_on_deformed, rival_poses, telling_pairs

    contact = ContactRegions.none(len(scene.cloud))
    flip_margin, decided, fit, focus = float(coarse.flip_margin), None, None, None
    agreed, spread = frozenset(), None
    init = None if prior is None else prior.fit
    # near-symmetric: the close rivals are fitted too, at the same time as the chosen pose
    check = prior is None and bool(coarse.rivals) and flip_margin < cfg.coarse.deformed_check_below
    rivals = rival_poses(coarse, model_ref, places, points, point_normals, cfg) if check else []
    # slides of the chosen pose along the stack (a swollen stack fits rigidly against either end):
    # fitted in full too, and not rivals where they end up as the chosen pose's answer
    slides = [] if not check or cfg.stages != "full" or cfg.focus.only is not None else [
        (r.name, PosedReference.make(model_ref, places, r.placement, r.transform, points, point_normals))
        for r in coarse.slide_rivals(cfg.coarse, model_ref.stack_axis, np.asarray(model_ref.points).mean(axis=0),
                                     model_ref.stack_span[1] - model_ref.stack_span[0])]
    workers = _threads.n_workers(cfg.fine.bcpd.threads)
    if (rivals or slides) and workers > 1:  # each fit on its share of the cores (the results do not depend on it)
        share = max(1, workers // min(workers, 1 + len(rivals) + len(slides)))
        fit_cfg = cfg.model_copy(update={"fine": cfg.fine.model_copy(update={
            "bcpd": cfg.fine.bcpd.model_copy(update={"threads": share})})})
    else:
        fit_cfg = cfg

    def fit_on(p, cloud, tree, c=fit_cfg):
        return p.fit(cloud, c, tree, init=init)

    def field_on(p, cloud, tree, c=fit_cfg):
        # a rival's BCPD++ alone: the deformed check compares the smooth fields, nothing else
        return p.fit(cloud, c, tree, corrections=False)

    def clean_fit(p: PosedReference, cloud, tree, fitter=None):
        """A fit under ``p`` kept clear of contact: scan regions touching its deformed model that
        it does not explain are found, and the fit is made again without them. Returns the fit,
        the regions, and the scan it was fitted to (and its tree). The refit asks for all the
        cores: it is the last of the concurrent fits to end, the others' threads free up while it
        runs (the same numbers on any number of threads)."""
        fitter = fit_on if fitter is None else fitter
        f = fitter(p, cloud, tree)
        dense = np.arange(0, len(p.ref_cam), max(1, len(p.ref_cam) // 40000))  # ~1.5 mm apart: enough to tell 3 mm
        con = find_contact(cloud, f.deform_rows(p.ref_cam, dense), cfg.contact)
        if con.n_regions:
            cloud = cloud.subset(~con.removed)
            tree = kd_tree(cloud.points)
            f = fitter(p, cloud, tree, cfg)
        return f, con, cloud, tree

    if cfg.stages == "full":
        on_stage("fine_registration")
        if cfg.focus.only is not None:
            from .focus import focus_fine_stage

            pose, cloud, tree, region_fit, focus = focus_fine_stage(pose, scene.cloud, scene.tree, points, coarse, cfg)
            fit_on = lambda p, cloud, tree, c=None: region_fit(p, cloud, tree)  # noqa: E731 (its own settings)
            scene = replace(scene, cloud=cloud, tree=tree)
            contact = ContactRegions.none(len(scene.cloud))
        # the chosen pose and its close rivals, all at once: decided on the deformed models, where
        # the telling features line up, each fitted clear of its own contact regions (a jaw
        # pulling the right pose's fit by millimetres made it lose to its rivals: held-out
        # campaign 7373, 3 of 3 cases); rivals: BCPD++ alone (what the check compares); a rival
        # that wins gets the corrections on top of its BCPD++ fit
        tasks = [lambda: clean_fit(pose, scene.cloud, scene.tree)]
        tasks += [lambda p=p: clean_fit(p, scene.cloud, scene.tree, field_on) for _, p in rivals]
        tasks += [lambda p=p: clean_fit(p, scene.cloud, scene.tree) for _, p in slides]
        if rivals:  # where the poses differ: the rigid poses tell, not the fits
            tasks.append(lambda: telling_pairs([pose] + [p for _, p in rivals], model_ref, places, cfg))
        chosen, *fitted = _run_all(tasks, workers)
        telling = fitted.pop() if rivals else None
        fitted, slid = fitted[:len(rivals)], [f[0] for f in fitted[len(rivals):]]
        fit, contact = chosen[:2]
        if prior is not None:
            flip_margin, decided, agreed, spread = prior.flip_margin, prior.decided, prior.agreed, prior.spread
        elif check:
            agreed, spread = _agreed_slides(slides, slid, fit, cfg.coarse)
            flip_margin, pose, fit_won, decided = decide_on_deformed(
                pose, fit, coarse, model_ref, places, points, point_normals, scene.cloud, scene.tree, cfg,
                rivals=[(name, p, f[0]) for (name, p), f in zip(rivals, fitted)], telling=telling, agreed=agreed)
            if decided != "chosen":
                agreed, spread = frozenset(), None  # the slides were of the pose that lost
            if fit_won is not fit:
                _, contact, cloud, tree = next(f for f in fitted if f[0] is fit_won)
                fit = pose.fit(cloud, cfg, tree, field=fit_won)
    hidden_model = np.zeros(len(pose.ref_cam), bool)
    hidden_pts = np.zeros(len(points), bool)
    if scene.fixture_cam is not None:
        eyes = view_centres(scene.T_obj_to_cam, scene.view_angles_deg)
        hidden_model = hidden_by_mesh(pose.ref_cam, pose.ref_normals_cam, eyes, scene.fixture_cam,
                                      cfg.contact.hidden_contact_mm)
        hidden_pts = hidden_by_mesh(pose.points_cam, pose.point_normals_cam, eyes, scene.fixture_cam,
                                    cfg.contact.hidden_contact_mm)
    if fit is not None:
        sigma = fit.sigma_posterior_mm if spread is None else np.hypot(fit.sigma_posterior_mm, spread)
        return _Fitted(pose, fit, fit.points, fit.normals, sigma, fit.model,
                       ~hidden_model[fit.fine.source_index], hidden_model, hidden_pts, contact, flip_margin, decided,
                       focus, agreed, spread), scene
    return _Fitted(pose, None, pose.points_cam, pose.point_normals_cam, np.full(len(points), float(coarse.fit_rmse_mm)),
                   pose.ref_cam, ~hidden_model, hidden_model, hidden_pts, contact, flip_margin, decided, focus), scene


def _seen_sigma(fitted: _Fitted, scene: _Scene, cfg: PipelineConfig):
    """The fit's quality measures and what reports a point's sigma and seen count:
    (fit_quality's dict, SeenSigma, VerticalGap or None)."""
    from .quality import SeenSigma, fit_quality, vertical_gap

    contact, pose = fitted.contact, fitted.pose
    counted = ~contact.removed
    fq = fit_quality(fitted.model, scene.cloud, scene.tree, cfg.gates, model_expected=fitted.model_expected,
                     scan_counted=counted)
    seen_tree = scene.tree if not contact.removed.any() else kd_tree(scene.cloud.points[counted])
    gap = None
    if fitted.fit is not None:
        si = fitted.fit.fine.source_index
        up = pose.T_ref_to_cam[:3, :3] @ pose.reference_up(scene.T_obj_to_cam)
        gap = vertical_gap(pose.ref_cam[si], pose.ref_normals_cam[si], fitted.model, up, pose.axes_cam)
    return fq, SeenSigma(seen_tree, fq["seen_radius_mm"], cfg.stages == "rigid", contact, cfg, gap), gap


def _assess(points: SupportPoints, fitted: _Fitted, coarse, scene: _Scene, model_ref, cfg: PipelineConfig,
            seen_sigma):
    """Quality measures, each point's sigma and the gates: (Quality, GateInputs, GateReport).
    ``seen_sigma``: :func:`_seen_sigma` of the same fit."""
    from .quality import Quality, across_axes, lateral_deformation, section_tilt, stack_irregularity, stack_strain

    contact, pose = fitted.contact, fitted.pose
    fq, seen_and_sigma, gap = seen_sigma
    seen, sigma, c_dist = seen_and_sigma(fitted.points_cam, fitted.sigma_post, fitted.normals_cam)
    dvec = fitted.points_cam - pose.points_cam
    disp = np.linalg.norm(dvec, axis=1)
    lateral = np.linalg.norm(across_axes(dvec, pose.axes_cam), axis=1)
    shift = irregular = bending = strain = tilt = 0.0
    if fitted.fit is not None:
        irregular = max(stack_irregularity(pose.points_cam, fitted.points_cam, a) for a in pose.axes_cam)
        # the whole model's mean motion across the stack axis (and a lattice's second direction)
        rigid_model = pose.ref_cam[fitted.fit.fine.source_index]  # the fitted model's rows, before the fit
        mvec = (fitted.model - rigid_model).mean(axis=0)
        shift = float(np.linalg.norm(across_axes(mvec[None], pose.axes_cam)))
        bending = lateral_deformation(rigid_model, fitted.model, pose.axes_cam)
        strain = max(stack_strain(rigid_model, fitted.model, a) for a in pose.axes_cam)
        tilt = section_tilt(rigid_model, fitted.model, pose.axes_cam[0])  # a holder's rows: its stack axis
    cert = coarse.certificate
    # the feature matches that support the pose kept (a rival's, when the deformed check chose it)
    won = next((r for r in coarse.rivals if r.name == fitted.decided), None)
    n_in = int(coarse.n_inliers if won is None else won.n_inliers)
    gq = GateInputs(
        rigid_valid=bool(coarse.valid), rigid_inliers=n_in,
        rigid_inlier_ratio=n_in / coarse.n_correspondences if coarse.n_correspondences else 0.0,
        certified=None if cert is None else bool(cert.certified), flip_margin=fitted.flip_margin,
        rigid_rmse_mm=float(coarse.fit_rmse_mm), fit_residual_mm=fq["fit_residual_mm"], coverage=fq["coverage"],
        scan_explained=fq["scan_explained"], displacement_mm=disp, lateral_displacement_mm=lateral,
        sigma_mm=sigma, seen_points=seen, ids=points.ids, fixture_hidden=fitted.hidden_pts,
        contact_fraction=contact.fraction, stack_periodicity=float(model_ref.stack_periodicity),
        lateral_shift_mm=shift, lateral_deformation_mm=bending, stack_irregularity_mm=irregular,
        stack_strain=strain, section_tilt_deg=tilt,
        stack_length_mm=model_ref.stack_span[1] - model_ref.stack_span[0],
        view_gap_mm=float("nan") if scene.counts.get("view_gap_mm") is None else float(scene.counts["view_gap_mm"]),
        rival_about_up=_closest_rival_about_up(coarse, fitted),
    )
    report = evaluate_gates(gq, cfg.gates)
    quality = Quality.of(coarse, gq, report, fq, placement=pose.placement, scan_points=len(scene.cloud),
                         scan_points_on_fixture=scene.n_on_fixture, contact=contact,
                         hidden_model=fitted.hidden_model, sigma_post=fitted.sigma_post, contact_distance_mm=c_dist,
                         acquisition=scene.counts, decided_on_deformed=fitted.decided, focus=fitted.focus,
                         deformation=None if fitted.fit is None else fitted.fit.info,
                         vertical_gap_mm=None if gap is None else gap.gap_mm)
    return quality, gq, report


def _reasons(report, calibration, n_points: int) -> tuple[str, ...]:
    """The module-level reasons: the tripped gates', no robot frame, how many points are not ok."""
    reasons = list(report.reasons)
    if calibration is None or calibration.camera_to_robot is None:
        reasons.append("The calibration has no camera_to_robot: no robot coordinates (camera and object frames only; "
                       "run `batloc calibrate hand-eye`).")
    if report.status == "partial":
        n_bad = sum(s != "ok" for s in report.point_status)
        reasons.append(f"{n_bad} of {n_points} support points are not ok (uncertain or unseen): mill only the "
                       "ok ones; re-scan or check the rest.")
    return tuple(reasons)


def _rigid_fitness(pose: PosedReference, tree: cKDTree, cfg: PipelineConfig) -> float:
    """The coarse stage's fitness of the posed reference (about 20,000 of its points): the fraction
    with a scan point within its fitness distance."""
    from .registration.coarse import _score

    thr = cfg.coarse.fit_threshold_factor * cfg.coarse.features.voxel_mm
    P = pose.ref_cam[:: max(1, len(pose.ref_cam) // 20000)]
    return _score(tree, P, np.eye(4), thr)[0] if len(P) else 0.0


def warm_fitness(result: LocalizationResult) -> float:
    """The rigid fitness of ``result``'s pose on its own scan (what a later
    ``localize(warm_start=result)`` compares the new scan's with), computed on the first call and
    kept: the cell service asks for it right after the speculation, while the table turns, so the
    job after the last view does not wait for it, and a one-shot run never pays for it."""
    ex = result.extras or {}
    v = ex.get("rigid_fitness")
    return float(v() if callable(v) else v)


def _warm_prior(warm_start: LocalizationResult | None, model_ref, points: SupportPoints, scene: _Scene,
                cfg: PipelineConfig):
    """What ``localize`` keeps of a run on fewer views (``warm_start``): (coarse result, pose,
    fitted) when it can be refined here, else None; and what ``quality.warm_start`` reports.

    It is kept when it ran on the same reference model, points and configuration, under the full
    pipeline without ``--only``, and its rigid pose explains the full scan no worse than its own
    (fitness drop at most ``warm_start.max_fitness_drop``): a new view that contradicts the pose
    sends the job through the whole pipeline."""
    if warm_start is None:
        return None, None
    ex = warm_start.extras or {}
    fitted = ex.get("fitted")
    info = {"views_before": ex.get("n_views"), "kept": False}
    usable = (fitted is not None and fitted.fit is not None and fitted.focus is None and cfg.stages == "full"
              and cfg.focus.only is None and ex.get("reference_model") is model_ref
              and tuple(ex.get("point_ids", ())) == tuple(points.ids)
              and warm_start.parameters == cfg.model_dump(mode="json"))
    if not usable:
        info["why_not"] = "not the same reference, points or configuration"
        return None, info
    before = warm_fitness(warm_start)
    after = _rigid_fitness(fitted.pose, scene.tree, cfg)
    info.update(rigid_fitness_before=before, rigid_fitness=after)
    if after < before - cfg.warm_start.max_fitness_drop:
        info["why_not"] = "the rigid pose fits the full scan worse than the earlier one"
        return None, info
    info["kept"] = True
    return (ex["coarse"], fitted.pose, fitted), info


def localize(reference: Cloud, points: SupportPoints, *, scan: Cloud | None = None, views=None,
             merged=None, calibration: Calibration | None = None,
             fixture: tuple[np.ndarray, np.ndarray] | None = None, config: PipelineConfig | str | None = None,
             table_angle_deg: float = 0.0, on_stage: StageCallback = _noop,
             warm_start: LocalizationResult | None = None) -> LocalizationResult:
    """Locate the support points on the scanned module.

    Parameters
    ----------
    reference : ReferenceModel or Cloud
        Reference model (from :func:`batloc.reference.build_reference`), reference frame (any
        axes), mm, outward normals. A plain Cloud is taken as what the cameras see; its resting
        orientations come from its convex hull.
    points : SupportPoints
        Planned support points, reference frame.
    scan : Cloud, optional
        One camera-frame cloud at table angle 0 (a capture, or already merged).
    views : ViewSet or iterable of (angle_deg, Cloud), optional
        Turntable captures.
    merged : MergeResult, optional
        Views already preprocessed and merged as they arrived (:meth:`Merger.finish`); exactly one
        of ``scan``/``views``/``merged``. Its ``view_angles_deg`` (if any) place the cameras for
        the fixture's occlusion.
    calibration : Calibration, optional
        ``object_to_camera`` (needed for views, the fixture and the object frame) and
        ``camera_to_robot``.
    fixture : (vertices (V, 3), triangles (F, 3)), optional
        What holds the module, object frame, mm (turns with the table): its scan points are
        removed first, the reference points it hides are expected unseen.
    config : PipelineConfig or preset name, optional
        Default: preset ``B``.
    table_angle_deg : float
        The table angle at which the robot works (degrees); sets the robot frame coordinates.
    on_stage : callable, optional
        Progress hook, called with each stage's name as it starts.
    warm_start : LocalizationResult, optional
        A result of this function on fewer views of the same module (same reference model,
        points and configuration; the cell service's streaming mode). Its coarse pose and its
        decision between near-symmetric poses are kept when the pose fits this scan no worse
        (:class:`~batloc.config.WarmStartConfig`), and the deformation is refined from its fit
        in a few BCPD loops; the contact regions, the corrections, every quality measure and
        gate are computed on this scan. ``quality.warm_start`` says what was kept. Otherwise
        the whole pipeline runs.

    Returns
    -------
    LocalizationResult
        ``status`` ``ok`` (every point ok), ``partial`` (some points uncertain or unseen) or
        ``rejected`` (a module gate tripped, see :mod:`batloc.gates`: no coordinates). The
        function itself does not raise for a rejection.

    Raises
    ------
    InputError
        Inputs that cannot be right: support points off the reference surface, views without a
        turntable calibration, a fixture without one, a scan with nothing left to register.
    """
    from .placement import Placement
    from .registration.coarse import coarse_register
    from .registration.decide import PosedReference

    cfg = resolve_config(config)
    if cfg.focus.only is not None:  # --only: the selected points alone (batloc.focus)
        from .focus import select_points

        points = select_points(points, cfg.focus.only)[0]
    model_ref = _checked_reference(reference, points, scan, views, merged, calibration, fixture, cfg)  # step 1
    t_start = time.perf_counter()
    scene = _acquire_scene(scan, views, merged, calibration, fixture, cfg, on_stage)  # step 2
    T_obj_to_cam = scene.T_obj_to_cam
    on_stage("coarse_registration")  # step 3a: rigid pose under each resting orientation
    t0 = time.perf_counter()
    places = _placements(model_ref, cfg)
    point_normals = _support_normals(points, model_ref)
    kept, warm_info = _warm_prior(warm_start, model_ref, points, scene, cfg)
    prior = None
    if kept is not None:  # the pose from fewer views, checked on this scan
        coarse, pose, prior = kept
    else:
        coarse = coarse_register(model_ref, scene.cloud, config=cfg.coarse, placements=places, scan_tree=scene.tree,
                                 up_camera=None if T_obj_to_cam is None else T_obj_to_cam[:3, 2].copy())
        pose = PosedReference.make(model_ref, places, coarse.placement, coarse.reference_to_camera, points,
                                   point_normals)
    scene.timings["coarse_registration"] = time.perf_counter() - t0
    t0 = time.perf_counter()  # steps 3b, 3c: deform (and decide a near-symmetric pose on the deformed models)
    fitted, scene = _deform(pose, coarse, model_ref, places, points, point_normals, scene, cfg, on_stage, prior)
    scene.timings["fine_registration"] = time.perf_counter() - t0
    # sigma and gates (the support points'), and the milling paths on the deformed surface, at once
    seen = _seen_sigma(fitted, scene, cfg)
    (quality, gq, report), paths = _run_all([
        lambda: _assess(points, fitted, coarse, scene, model_ref, cfg, seen),
        lambda: _follow(points, point_normals, model_ref, fitted, seen[1], calibration, table_angle_deg, cfg,
                        float(coarse.fit_rmse_mm))], _threads.n_workers(cfg.fine.bcpd.threads))
    scene.timings["total"] = time.perf_counter() - t_start
    localized = to_frames(points.ids, points.xyz, fitted.points_cam, gq.sigma_mm, calibration,  # step 4
                          table_angle_deg, normals_camera=fitted.normals_cam, status=report.point_status,
                          reasons=report.point_reasons, paths=points.paths)
    rejected = report.status == "rejected"
    quality_d = quality.to_dict()
    if warm_info is not None:
        quality_d["warm_start"] = warm_info
    placement = Placement(fitted.pose.reference_up(T_obj_to_cam), np.asarray(model_ref.stack_axis, float),
                          "given" if cfg.reference.placement.reference_up is not None else "found",
                          fitted.pose.placement, model_ref.stack_periodicity)
    return LocalizationResult(
        status=report.status, reasons=_reasons(report, calibration, len(points)), preset=cfg.name,
        points=localized.withheld() if rejected else localized,
        reference_to_camera=fitted.pose.T_ref_to_cam, quality=quality_d, timings_s=scene.timings,
        parameters=cfg.model_dump(mode="json"), table_angle_deg=float(table_angle_deg), placement=placement,
        paths=tuple(p.withheld() for p in paths) if rejected else paths,
        extras={"scan": scene.cloud, "model_deformed": fitted.model, "reference_camera": fitted.pose.ref_cam,
                "coarse": coarse, "gate_inputs": gq, "points_estimated": localized, "contact": fitted.contact,
                "deform": None if fitted.fit is None else fitted.fit.deform,  # posed reference (camera) -> deformed
                "deformation_fit": fitted.fit, "quality": quality,
                # what a later call's warm_start= takes up (the service's streaming mode)
                "fitted": fitted, "reference_model": model_ref, "point_ids": tuple(points.ids),
                "n_views": len(scene.view_angles_deg) if merged is None else merged.n_views,
                # the pose's fitness on this scan, computed when first asked for (warm_fitness)
                "rigid_fitness": functools.cache(functools.partial(_rigid_fitness, fitted.pose, scene.tree, cfg))},
    )
