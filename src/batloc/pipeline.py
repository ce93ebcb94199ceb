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
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .config import PipelineConfig, resolve_config
from .errors import InputError
from .focus import focus_fine_stage, select_points
from .gates import GateInputs, evaluate_gates
from .result import LocalizationResult, LocalizedPoints
from .transforms import apply, make_transform, rot_z
from .types import Calibration, Cloud, SupportPoints
from .uncertainty import calibrated_sigma

log = logging.getLogger(__name__)

__all__ = ["localize", "acquire", "to_frames", "check_points_on_reference", "warm_up", "StageCallback"]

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
        Point counts per stage.
    """
    from .acquisition import Merger, preprocess_scan

    o2c = None if calibration is None else calibration.object_to_camera
    if merged is not None:
        res = merged
    elif views is not None:
        if o2c is None:
            raise InputError(None, "merging views needs object_to_camera in the calibration file "
                             "(run `batloc calibrate turntable`)")
        on_stage("preprocessing")
        merger = Merger(o2c, config=config.preprocess)
        for angle, cloud in views:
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
    coarse_register(ref, scan, up_camera=np.array([0.0, 0.0, 1.0]),
                    placements=[(np.array([0.0, 0.0, 1.0]), np.ones(len(ref), bool))])
    fine_register(apply(T, P), scan.points, apply(T, P[:5]), FineConfig(n_points=400),
                  reference_normals=N @ T[:3, :3].T, scan_normals=scan.normals)
    return time.perf_counter() - t0


def to_frames(ids, reference_xyz, camera_xyz, sigma_mm, calibration: Calibration | None,
              table_angle_deg: float = 0.0, *, normals_camera: np.ndarray | None = None, status=(), reasons=(),
              paths=None) -> LocalizedPoints:
    """Step 4: camera-frame support points (and normals) into the object and robot frames (where calibrated)."""
    obj = rob = n_obj = n_rob = None
    T_c2o = T_c2r = None
    if calibration is not None and calibration.object_to_camera is not None:
        o2c = calibration.object_to_camera
        T_c2o = np.linalg.inv(o2c)
        if calibration.camera_to_robot is not None:
            T_c2r = calibration.camera_to_robot @ o2c @ rot_z(table_angle_deg) @ T_c2o
    elif calibration is not None and calibration.camera_to_robot is not None:
        if table_angle_deg != 0.0:
            raise InputError(None, "--table-angle needs object_to_camera in the calibration file")
        T_c2r = calibration.camera_to_robot
    if T_c2o is not None:
        obj = apply(T_c2o, camera_xyz)
        n_obj = None if normals_camera is None else apply(T_c2o, normals_camera, rotate_only=True)
    if T_c2r is not None:
        rob = apply(T_c2r, camera_xyz)
        n_rob = None if normals_camera is None else apply(T_c2r, normals_camera, rotate_only=True)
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
        from scipy.spatial import cKDTree

        surface = getattr(reference, "surface", None)  # a ReferenceModel keeps its hidden faces for this
        tree = cKDTree(reference.points if surface is None else np.vstack([reference.points, surface]))
        d, _ = tree.query(points.xyz, k=1)
        # a sampled surface has holes up to about two spacings (thin plates, hidden faces)
        sub = tree.data[:: max(1, len(tree.data) // 2000)]
        max_offset_mm = max_offset_mm + 2.0 * float(np.median(tree.query(sub, k=2)[0][:, 1]))
    else:
        from ._raycast import mesh_distance

        d = mesh_distance(points.xyz, reference)
    bad = np.flatnonzero(d > max_offset_mm)
    if len(bad):
        names = ", ".join(points.ids[i] for i in bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        raise InputError(path, f"support point(s) {names} lie up to {d[bad].max():.1f} mm off the reference "
                         f"surface (limit {max_offset_mm} mm): wrong reference, frame or units?")


def fit_quality(model: np.ndarray, scan: Cloud, scan_tree, gates, *, model_expected: np.ndarray | None = None,
                scan_counted: np.ndarray | None = None) -> dict:
    """How well a fitted model (M, 3) explains a scan, independent of the scan's density.

    ``fit_residual_mm``: median point-to-plane distance of model points to their nearest scan
    point (plain distance where the scan has no normals); ``coverage``: fraction of model points
    with a scan point within ``near`` (point-to-plane) and not farther than the sampling allows;
    ``scan_explained``: the same, from the scan to the model; ``seen_radius_mm``: the radius the
    unseen-region gate uses (``gates.seen_radius_mm``, widened to 2.5 scan spacings for sparse scans).
    ``model_expected`` (bool (M,)): the model points a camera can see (not hidden by a fixture),
    the only ones coverage counts; ``scan_counted`` (bool (N,)): the scan points that should be
    on the module (not the fixture's, not contact regions), the only ones ``scan_explained`` counts.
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
    covered = (r <= near) & lateral_ok
    exp = np.ones(len(model), bool) if model_expected is None else np.asarray(model_expected, bool)
    coverage = float(np.mean(covered[exp])) if exp.any() else 0.0
    cnt = np.flatnonzero(np.ones(len(S), bool) if scan_counted is None else np.asarray(scan_counted, bool))
    qi = cnt[:: max(1, len(cnt) // 20000)]
    q = S[qi]
    nq = None if scan.normals is None else scan.normals[qi]
    d2, k = model_tree.query(q, k=1)
    r2 = d2 if nq is None else np.abs(np.einsum("ij,ij->i", q - model[k], nq))
    explained = float(np.mean((r2 <= near) & (d2 <= max(near, 2.0 * model_spacing)))) if len(q) else 0.0
    return {"fit_residual_mm": float(np.median(r[exp] if exp.any() else r)), "coverage": coverage,
            "scan_explained": explained, "scan_spacing_mm": scan_spacing, "model_spacing_mm": model_spacing,
            "seen_radius_mm": max(gates.seen_radius_mm, 2.5 * scan_spacing)}


def _support_normals(points: SupportPoints, ref: Cloud) -> np.ndarray:
    """Outward unit normals of the support points (reference frame): the points file's where it
    has them (signed to agree with the reference surface), else the nearest reference point's."""
    from scipy.spatial import cKDTree

    tree = getattr(ref, "tree", None)  # a ReferenceModel has one built already
    near = ref.normals[(cKDTree(ref.points) if tree is None else tree).query(points.xyz, k=1)[1]]
    if points.normals is None:
        return near
    n = np.asarray(points.normals, float)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return np.where((np.einsum("ij,ij->i", n, near) < 0)[:, None], -n, n)


@dataclass(frozen=True)
class _Posed:
    """The reference and the support points under one rigid pose (camera frame)."""

    k: int
    T: np.ndarray
    ref_cam: np.ndarray
    ref_n: np.ndarray
    sp_rigid: np.ndarray
    pn_cam: np.ndarray
    stack_axis: np.ndarray

    @classmethod
    def make(cls, model, places, k: int, T: np.ndarray, points: SupportPoints, point_normals: np.ndarray) -> _Posed:
        """``point_normals``: the support points' outward normals, reference frame (:func:`_support_normals`)."""
        T = np.asarray(T, float)
        ref_k = model.subset(places[k][1])
        return cls(k, T, apply(T, ref_k.points), apply(T, ref_k.normals, rotate_only=True), apply(T, points.xyz),
                   apply(T, point_normals, rotate_only=True),
                   apply(T, np.asarray(model.stack_axis, float), rotate_only=True))

    def reference_up(self, o2c) -> np.ndarray:
        """The reference direction registered onto the table's up axis (or the candidate's)."""
        if o2c is None:
            return np.asarray(self.T[:3, :3].T @ np.array([0.0, -1.0, 0.0]))
        u = self.T[:3, :3].T @ np.asarray(o2c, float)[:3, 2]
        return u / np.linalg.norm(u)


def _follow(points: SupportPoints, point_normals, model, pose: _Posed, fit, sp_cam, normals, sigma_post,
            seen_and_sigma, calibration, table_angle_deg: float, cfg: PipelineConfig, rigid_sigma_mm: float):
    """The milling paths on the deformed surface (:func:`batloc.engagement.follow_paths`), each
    sample's sigma and status from the same calibration and gates as the support points'."""
    from .engagement import PathField, follow_paths

    if not points.paths or not any(points.paths):
        return ()
    gates = cfg.gates

    def verdict(X, _n, s_post):
        n_seen, s, _ = seen_and_sigma(X, s_post)
        status = np.where(n_seen < gates.min_seen_points, "unseen",
                          np.where(~(s <= gates.max_sigma_mm), "uncertain", "ok"))
        return s, status, n_seen

    def frames(X, N):
        loc = to_frames((), X, X, np.zeros(len(X)), calibration, table_angle_deg, normals_camera=N)
        return {"object": loc.object, "robot": loc.robot, "normal_object": loc.normal_object,
                "normal_robot": loc.normal_robot}

    field = PathField(
        np.asarray(model.points, float), np.asarray(model.normals, float),
        getattr(model, "surface", None),  # a ReferenceModel keeps its hidden faces for this
        point_normals, pose.T,
        None if fit is None else fit.deform,
        None if fit is None else (lambda X: fit.fine.deformation.transform(X, return_std=True)[1]),
        np.asarray(sp_cam, float), np.asarray(normals, float), np.asarray(sigma_post, float), verdict, frames,
        rigid_sigma_mm)
    return follow_paths(points.ids, points.xyz, points.paths, field, gates)


def _decide_on_deformed(pose, fit, coarse, model, places, points, point_normals, cloud, scan_tree, cfg):
    """Decide between the chosen rigid pose and its close rivals on the deformed models: the rigid
    fitness cannot, since a swollen stack misplaces the telling features of every rigid pose by
    millimetres, and those features are a small share of the surface.

    The deformation is fitted under each rival in another resting orientation (upside down, end
    for end) whose coarse margin is below ``coarse.deformed_check_below`` (at most
    ``coarse.max_deformed_rivals`` of them), and every two poses are compared where they differ
    (:func:`~batloc.registration.coarse.asymmetry_scores`, differences of at least
    ``coarse.deformed_telling_mm``): a pose wins a pair when it explains more of its own telling
    points by at least ``coarse.deformed_min_margin``. The pose that wins every pair is kept,
    with the smallest of its wins as its margin; when none does (a module that looks the same
    turned over: no telling points, or fractions within noise) the result is ambiguous (margin
    0). On a module with telling features the right pose explains nearly all of its own and a
    wrong one few (measured 0.5-1.0 apart on the twin's variants).

    Rivals on the chosen resting face (turned about the up axis) keep the coarse stage's fitness
    margin, which caps the result's, unless ``coarse.deformed_rivals == "all"``: deciding those
    too resolved horizontal stacks end for end, but a prismatic stack gripped by jaws then had
    ``ok`` points 2.7 mm off (its coarse rotation 0.14 degrees off), so it is not the default.

    The comparison uses BCPD++'s smooth field only: it follows the stack's swelling (so the
    telling features of the right pose line up) but cannot make the millimetre steps a wrong
    pose needs (the along-stack step could: it shifts each cross-section on its own).

    Returns
    -------
    margin : float
    pose : _Posed
    fit : DeformationFit
    winner : str
        ``"chosen"``, or the name of the rival that won (``pose``/``fit`` are then its).
    """
    from .deformation import fit_deformation
    from .registration.coarse import asymmetry_scores

    c = cfg.coarse
    every = c.deformed_rivals == "all"
    close = coarse.deformed_check_rivals(c)
    if not close:
        return float(coarse.flip_margin), pose, fit, "chosen"
    # unless told otherwise, rivals in the chosen orientation (a turn about the up axis) keep the
    # coarse stage's margin
    same = 1.0 if every else min((r.margin for r in coarse.rivals if r.placement == pose.k), default=1.0)
    cands = [("chosen", pose, fit)]
    for r in close:
        p = _Posed.make(model, places, r.placement, r.transform, points, point_normals)
        cands.append((r.name, p, fit_deformation(p.ref_cam, p.ref_n, cloud, p.sp_rigid, p.pn_cam, p.stack_axis,
                                                 cfg, scan_tree)))
    sub = max(1, len(model) // 60000)
    ref = np.asarray(model.points)[::sub]
    n = len(cands)
    wins = np.full((n, n), np.inf)  # wins[i, j]: how much better i explains its telling points than j
    for i in range(n):
        for j in range(i + 1, n):
            (_, pi, fi), (_, pj, fj) = cands[i], cands[j]
            si, sj, nt = asymmetry_scores(
                ref, places[pi.k][1][::sub], places[pj.k][1][::sub], np.linalg.inv(pi.T) @ pj.T,
                lambda P, f=fi, q=pi: f.fine.deformation.transform(apply(q.T, P)),
                lambda P, f=fj, q=pj: f.fine.deformation.transform(apply(q.T, P)),
                cloud.points, cloud.normals, scan_tree, c, min_mm=c.deformed_telling_mm)
            log.info("deformed check: %s %.3f vs %s %.3f (%d telling points)", cands[i][0], si, cands[j][0], sj, nt)
            d = si - sj if np.isfinite(si) and np.isfinite(sj) else 0.0
            wins[i, j], wins[j, i] = d, -d
    best = wins.min(axis=1)
    w = int(np.argmax(best))
    if best[w] < c.deformed_min_margin:
        return 0.0, pose, fit, "chosen"
    name, p, f = cands[w]
    return float(min(best[w], same)), p, f, name


def _placements(model, cfg: PipelineConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """The resting orientations to search: the model's, or the configured up direction alone."""
    given = cfg.reference.placement.reference_up
    if given is not None and model.source != "given":  # told at localize time, not when the model was built
        from .placement import unit_vector

        return [(unit_vector(given, "reference_up"), np.ones(len(model), bool))]
    return [(c.up, model.visible[k]) for k, c in enumerate(model.candidates)]


def localize(reference: Cloud, points: SupportPoints, *, scan: Cloud | None = None, views=None,
             merged=None, calibration: Calibration | None = None,
             fixture: tuple[np.ndarray, np.ndarray] | None = None, config: PipelineConfig | str | None = None,
             table_angle_deg: float = 0.0, on_stage: StageCallback = _noop) -> LocalizationResult:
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
    from scipy.spatial import cKDTree

    from .contact import (
        ContactRegions,
        contact_sigma,
        find_contact,
        fixture_in_camera,
        hidden_by_mesh,
        points_near_mesh,
        view_centres,
    )
    from .deformation import fit_deformation
    from .placement import Placement
    from .reference import as_reference_model
    from .registration.coarse import coarse_register

    cfg = resolve_config(config)
    if cfg.focus.only is not None:  # --only: the selected points alone (batloc.focus)
        points = select_points(points, cfg.focus.only)[0]
    if sum(x is not None for x in (scan, views, merged)) != 1:
        raise InputError(None, "give exactly one of a scan, a views folder or merged views")
    model_ref = as_reference_model(reference, cfg.reference)
    check_points_on_reference(points, model_ref, cfg.gates.max_point_offset_mm)
    o2c = None if calibration is None else calibration.object_to_camera
    if fixture is not None and o2c is None:
        raise InputError(None, "a fixture is given in the object frame: the calibration needs object_to_camera "
                         "(run `batloc calibrate turntable`)")
    t_start = time.perf_counter()
    views = None if views is None else list(views)
    cloud, timings, counts = acquire(scan, views, calibration, cfg, on_stage, merged=merged)
    if views is not None:
        angles = [float(a) for a, _ in views]
    else:  # a merged scan: the turntable's usual 8 views, 45 degrees apart
        angles = list(getattr(merged, "view_angles_deg", None) or np.arange(8) * 45.0)
    fix_cam, n_on_fixture = None, 0
    if fixture is not None:
        fix_cam = fixture_in_camera(fixture[0], fixture[1], o2c)
        on_fix = points_near_mesh(cloud.points, fix_cam, cfg.contact.fixture_margin_mm)
        n_on_fixture = int(on_fix.sum())
        cloud = cloud.subset(~on_fix)
    if len(cloud) < 100:
        raise InputError(None, f"only {len(cloud)} scan points survived preprocessing: nothing to register "
                         "(check the crop volume and the calibration)")

    # ---- step 3a: rigid pose under each resting orientation
    on_stage("coarse_registration")
    t0 = time.perf_counter()
    up = None if o2c is None else o2c[:3, 2].copy()
    places = _placements(model_ref, cfg)
    scan_tree = cKDTree(cloud.points)
    coarse = coarse_register(model_ref, cloud, config=cfg.coarse, up_camera=up, placements=places,
                             scan_tree=scan_tree)
    timings["coarse_registration"] = time.perf_counter() - t0
    point_normals = _support_normals(points, model_ref)
    pose = _Posed.make(model_ref, places, coarse.placement, coarse.reference_to_camera, points, point_normals)

    # ---- step 3b: non-rigid fit, kept clear of whatever touches the module without being it
    t0 = time.perf_counter()
    contact = ContactRegions.none(len(cloud))
    fine_info: dict = {}
    flip_margin = float(coarse.flip_margin)
    fit_fn = fit_deformation
    if cfg.stages == "full":
        on_stage("fine_registration")
        if cfg.focus.only is not None:  # --only: the region's pose, scan and fit from here on (batloc.focus)
            pose, cloud, scan_tree, fit_fn, fine_info["focus"] = focus_fine_stage(pose, cloud, scan_tree, points,
                                                                                  coarse, cfg)
        fit = fit_fn(pose.ref_cam, pose.ref_n, cloud, pose.sp_rigid, pose.pn_cam, pose.stack_axis, cfg, scan_tree)
        if coarse.rivals and flip_margin < cfg.coarse.deformed_check_below:
            # near-symmetric: decide on the deformed models, where the telling features line up
            flip_margin, pose, fit, winner = _decide_on_deformed(pose, fit, coarse, model_ref, places, points,
                                                                 point_normals, cloud, scan_tree, cfg)
            fine_info["decided_on_deformed"] = winner
        dense = pose.ref_cam[:: max(1, len(pose.ref_cam) // 40000)]  # ~1.5 mm apart: enough to tell 3 mm
        contact = find_contact(cloud, fit.deform(dense), cfg.contact, scan_tree)
        if contact.n_regions:
            kept = cloud.subset(~contact.removed)
            fit = fit_fn(pose.ref_cam, pose.ref_n, kept, pose.sp_rigid, pose.pn_cam, pose.stack_axis, cfg,
                         cKDTree(kept.points))
    T = pose.T
    stack_axis = pose.stack_axis
    sp_rigid = pose.sp_rigid
    placement = Placement(pose.reference_up(o2c), np.asarray(model_ref.stack_axis, float),
                          "given" if cfg.reference.placement.reference_up is not None else "found",
                          pose.k, model_ref.stack_periodicity)
    hidden_model = np.zeros(len(pose.ref_cam), bool)
    hidden_pts = np.zeros(len(points), bool)
    if fix_cam is not None:
        eyes = view_centres(o2c, angles)
        hidden_model = hidden_by_mesh(pose.ref_cam, pose.ref_n, eyes, fix_cam, cfg.contact.hidden_contact_mm)
        hidden_pts = hidden_by_mesh(sp_rigid, pose.pn_cam, eyes, fix_cam, cfg.contact.hidden_contact_mm)
    if cfg.stages == "full":
        sp_cam, normals, sigma_post, model = fit.points, fit.normals, fit.sigma_posterior_mm, fit.model
        model_expected = ~hidden_model[fit.fine.source_index]
        fine_info.update(fit.info)
    else:
        sp_cam, normals, model = sp_rigid, pose.pn_cam, pose.ref_cam
        model_expected = ~hidden_model
        sigma_post = np.full(len(points), float(coarse.fit_rmse_mm))
    timings["fine_registration"] = time.perf_counter() - t0

    # ---- quality measures, uncertainty, verdicts
    counted = ~contact.removed
    fq = fit_quality(model, cloud, scan_tree, cfg.gates, model_expected=model_expected, scan_counted=counted)
    seen_tree = scan_tree if not contact.removed.any() else cKDTree(cloud.points[counted])

    def seen_and_sigma(X, s_post):
        """Scan points within the seen radius of each camera-frame point, and its reported sigma."""
        n_seen = np.array([len(ix) for ix in seen_tree.query_ball_point(X, fq["seen_radius_mm"])], int)
        # rigid only: no deformation model, the rigid fit's RMS is the honest error bar
        s = s_post if cfg.stages == "rigid" else calibrated_sigma(s_post, n_seen, cfg.uncertainty)
        c_term, c_d = contact_sigma(X, contact, cfg.contact)
        return n_seen, np.sqrt(s ** 2 + c_term ** 2), c_d

    seen, sigma, c_dist = seen_and_sigma(sp_cam, sigma_post)
    dvec = sp_cam - sp_rigid
    disp = np.linalg.norm(dvec, axis=1)
    lateral = np.linalg.norm(dvec - np.outer(dvec @ stack_axis, stack_axis), axis=1)
    cert = coarse.certificate
    gq = GateInputs(
        rigid_valid=bool(coarse.valid), rigid_inliers=int(coarse.n_inliers),
        rigid_inlier_ratio=float(coarse.inlier_ratio),
        certified=None if cert is None else bool(cert.certified), flip_margin=flip_margin,
        rigid_rmse_mm=float(coarse.fit_rmse_mm), fit_residual_mm=fq["fit_residual_mm"], coverage=fq["coverage"],
        scan_explained=fq["scan_explained"], displacement_mm=disp, lateral_displacement_mm=lateral,
        sigma_mm=sigma, seen_points=seen, ids=points.ids, fixture_hidden=hidden_pts,
        contact_fraction=contact.fraction, stack_periodicity=float(model_ref.stack_periodicity),
        rival_about_up=bool(coarse.rivals) and fine_info.get("decided_on_deformed", "chosen") == "chosen"
        and coarse.rivals[0].placement == coarse.placement,
    )
    report = evaluate_gates(gq, cfg.gates)
    timings["total"] = time.perf_counter() - t_start

    localized = to_frames(points.ids, points.xyz, sp_cam, sigma, calibration, table_angle_deg,
                          normals_camera=normals, status=report.point_status, reasons=report.point_reasons,
                          paths=points.paths)
    status = report.status
    reasons = list(report.reasons)
    if calibration is None or calibration.camera_to_robot is None:
        reasons.append("The calibration has no camera_to_robot: no robot coordinates (camera and object frames only; "
                       "run `batloc calibrate hand-eye`).")
    paths = _follow(points, point_normals, model_ref, pose, fit if cfg.stages == "full" else None, sp_cam, normals,
                    sigma_post, seen_and_sigma, calibration, table_angle_deg, cfg, float(coarse.fit_rmse_mm))
    if status == "rejected":
        paths = tuple(p.withheld() for p in paths)
    if status == "partial":
        n_bad = sum(s != "ok" for s in report.point_status)
        reasons.append(f"{n_bad} of {len(points)} support points are not ok (uncertain or unseen): mill only the "
                       "ok ones; re-scan or check the rest.")
    quality = {
        "rigid_inliers": gq.rigid_inliers,
        "rigid_inlier_ratio": gq.rigid_inlier_ratio,
        "rigid_correspondences": int(coarse.n_correspondences),
        "max_clique_size": int(coarse.max_clique_size),
        "certified": gq.certified,
        "flip_margin": gq.flip_margin,
        "placement_candidate": int(pose.k),
        "placement_fitness": list(coarse.placement_fitness),
        "coarse_chosen": coarse.chosen,
        "rigid_rmse_mm": gq.rigid_rmse_mm,
        "fit_residual_mm": fq["fit_residual_mm"],
        "coverage": fq["coverage"],
        "scan_explained": fq["scan_explained"],
        "scan_points": int(len(cloud)),
        "scan_points_on_fixture": n_on_fixture,
        "contact_regions": int(contact.n_regions),
        "contact_fraction": float(contact.fraction),
        "model_points_hidden_by_fixture": int(hidden_model.sum()),
        "rigid_flip_margin": float(coarse.flip_margin),
        "scan_spacing_mm": fq["scan_spacing_mm"],
        "seen_radius_mm": fq["seen_radius_mm"],
        "max_displacement_mm": float(disp.max()) if len(disp) else 0.0,
        "max_lateral_displacement_mm": float(lateral.max()) if len(lateral) else 0.0,
        "max_sigma_mm": float(np.max(sigma)) if len(sigma) else 0.0,
        "points_ok": int(sum(s == "ok" for s in report.point_status)),
        "per_point": [{"id": pid, "displacement_mm": float(disp[i]), "seen_points": int(seen[i]),
                       "sigma_posterior_mm": float(sigma_post[i]),
                       "contact_distance_mm": float(c_dist[i]) if np.isfinite(c_dist[i]) else None,
                       "hidden_by_fixture": bool(hidden_pts[i])}
                      for i, pid in enumerate(points.ids)],
        "gates": report.checks,
        "acquisition": counts,
        **fine_info,
    }
    return LocalizationResult(
        status=status,
        reasons=tuple(reasons),
        preset=cfg.name,
        points=localized if status != "rejected" else localized.withheld(),
        reference_to_camera=T,
        quality=quality,
        timings_s=timings,
        parameters=cfg.model_dump(mode="json"),
        table_angle_deg=float(table_angle_deg),
        placement=placement,
        paths=paths,
        extras={"scan": cloud, "model_deformed": model, "reference_camera": pose.ref_cam, "coarse": coarse,
                "gate_inputs": gq, "points_estimated": localized, "contact": contact,
                "deform": fit.deform if cfg.stages == "full" else None},  # posed reference (camera) -> deformed
    )
