"""A simulated case: the digital twin's module, deformation, placement, captures and truth, and
:func:`write_case`, which writes it in the contract's ``batloc simulate`` layout.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .. import io
from ..transforms import apply, rot_z, unit
from ._calib_scenes import CalibrationScene, handeye_scene, turntable_scene
from ._camera import CameraModel, capture, cast, make_scene
from ._config import ModuleSpec, SimConfig
from ._deform import Deformation, draw_deformation
from ._fixture import build_fixture, draw_fixture, has_block
from ._modules import build_module
from ._scene import draw_cell, make_stand, table_mesh

__all__ = ["SimCase", "Truth", "simulate_case", "small_case", "write_case", "TRUTH_HEADER",
           "SCAN_SUPPORT_RADIUS_MM"]

log = logging.getLogger(__name__)

#: Radius (mm) of :attr:`Truth.scan_support`.
SCAN_SUPPORT_RADIUS_MM = 3.0

TRUTH_HEADER = ("id,robot_x,robot_y,robot_z,camera_x,camera_y,camera_z,object_x,object_y,object_z,"
                "normal_robot_x,normal_robot_y,normal_robot_z,normal_camera_x,normal_camera_y,normal_camera_z,"
                "normal_object_x,normal_object_y,normal_object_z")

# independent random streams: default_rng([seed, stage])
_MODULE, _DEFORM, _CELL, _VIEWS, _TURNTABLE, _HANDEYE, _EXPORT, _FIXTURE = range(8)


def random_rigid(rng: np.random.Generator, max_offset_mm: float) -> np.ndarray:
    """A 4x4 rigid transform: a uniform rotation in SO(3), an offset uniform in a ball of radius
    ``max_offset_mm``."""
    q = rng.normal(size=4)
    w, x, y, z = unit(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    d = rng.normal(size=3)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = unit(d) * max_offset_mm * rng.random() ** (1 / 3)
    return T


@dataclass(frozen=True)
class Truth:
    """True position of every support point on the deformed module (mm).

    Attributes
    ----------
    ids : tuple of str, length N
    robot, camera, object : ndarray, shape (N, 3), at table angle 0
    visible : ndarray, shape (N,) bool, seen (unoccluded, not at grazing incidence) by >= 1 view
    visible_views : ndarray, shape (N, n_views) bool, per view
    scan_support : ndarray, shape (N,) int, scan points (noise and flying pixels included) within
        ``SCAN_SUPPORT_RADIUS_MM`` of the true position: how well the scan covers each point
    normal_robot, normal_camera, normal_object : ndarray, shape (N, 3), outward unit normal of the
        deformed surface at each point (``J^-T n`` of the deformation map's Jacobian by central
        differences, applied to the CAD normal), table angle 0
    fixture_views : ndarray, shape (N, n_views) bool, the line of sight to the point (in the
        image) is blocked by the fixture in that view
    """

    ids: tuple[str, ...]
    robot: np.ndarray
    camera: np.ndarray
    object: np.ndarray
    visible: np.ndarray
    visible_views: np.ndarray
    scan_support: np.ndarray
    normal_robot: np.ndarray
    normal_camera: np.ndarray
    normal_object: np.ndarray
    fixture_views: np.ndarray

    @property
    def hidden_by_fixture(self) -> np.ndarray:
        """(N,) bool: seen by no view, and blocked by the fixture in at least one."""
        return ~self.visible & self.fixture_views.any(axis=1)


@dataclass(frozen=True)
class SimCase:
    """One simulated disassembly-cell case with exact ground truth (all mm, numpy arrays).

    Attributes
    ----------
    seed : int
    config : SimConfig
    module : ModuleSpec
    reference_mesh : (V (n, 3), F (m, 3)), the undeformed CAD in the reference frame: the exported
        CAD's frame (``config.export_frame``), ``canonical_to_reference`` from the twin's own
    reference_part_ids : ndarray (m,), part of each triangle (index into ``part_names``)
    part_names, part_kinds : tuple of str
    deformed_mesh : (V (n, 3), F (m, 3)), the deformed module, reference frame, same triangles
    deformation : Deformation, its parameters (in the canonical frame)
    points : batloc.io.SupportPoints, on the CAD surface, reference frame (normals too)
    points_part : ndarray (N,), part each point sits on
    points_deformed : ndarray (N, 3), true deformed position, reference frame
    reference_to_object : (4, 4), the true placement on the table of the (exported) reference frame
    calibration : batloc.io.Calibration, true camera_to_robot and object_to_camera
    camera : CameraModel, full-resolution intrinsics; views are sampled every ``config.stride`` px
    views : list of (angle_deg, Cloud), raw captures in the camera frame at each table angle
    view_is_module : list of (n_i,) bool, returns from the module (noise and flying pixels included)
    view_clean : list of (n_i, 3), the noise-free hit points, same rows
    view_flying : list of (n_i,) bool, flying pixels
    scan : Cloud, the module returns of all views merged with the true calibration into the camera
        frame at angle 0
    truth : Truth
    params : dict, the case's parameters for case.json
    turntable_captures, handeye_captures : CalibrationScene or None
    timings_s : dict
    canonical_to_reference : (4, 4), the twin's canonical CAD frame (origin at the bottom face's
        centre, +z the stack, +y the terminal side) to the exported reference frame (identity for
        ``export_frame="canonical"``)
    fixture_mesh : (V (n, 3), F (m, 3)) or None, what holds the module (posts, block, jaws), object
        frame, as ``fixture.stl``; ``fixture_part_ids`` (m,) index ``fixture_part_names``
    """

    seed: int
    config: SimConfig
    module: ModuleSpec
    reference_mesh: tuple[np.ndarray, np.ndarray]
    reference_part_ids: np.ndarray
    part_names: tuple[str, ...]
    part_kinds: tuple[str, ...]
    deformed_mesh: tuple[np.ndarray, np.ndarray]
    deformation: Deformation
    points: io.SupportPoints
    points_part: np.ndarray
    points_deformed: np.ndarray
    reference_to_object: np.ndarray
    calibration: io.Calibration
    camera: CameraModel
    views: list
    view_is_module: list
    view_clean: list
    view_flying: list
    scan: io.Cloud
    truth: Truth
    params: dict
    turntable_captures: CalibrationScene | None = None
    handeye_captures: CalibrationScene | None = None
    timings_s: dict = field(default_factory=dict)
    canonical_to_reference: np.ndarray = field(default_factory=lambda: np.eye(4))
    fixture_mesh: tuple[np.ndarray, np.ndarray] | None = None
    fixture_part_ids: np.ndarray | None = None
    fixture_part_names: tuple[str, ...] = ()

    @property
    def canonical_to_object(self) -> np.ndarray:
        """The twin's canonical CAD frame on the table (4, 4)."""
        return self.reference_to_object @ self.canonical_to_reference

    @property
    def variant(self) -> dict:
        """The cell's variant: ``kind``, ``orientation``, ``fixture`` (``"none"`` when
        ``config.clamp`` is off), ``export_frame``."""
        return dict(self.params["variant"])

    @property
    def object_to_camera(self) -> np.ndarray:
        return self.calibration.object_to_camera

    @property
    def camera_to_robot(self) -> np.ndarray:
        return self.calibration.camera_to_robot

    @property
    def reference_to_camera(self) -> np.ndarray:
        """True rigid pose of the (undeformed) reference frame in the camera frame at angle 0."""
        return self.calibration.object_to_camera @ self.reference_to_object

    def view_to_camera0(self, angle_deg: float) -> np.ndarray:
        """4x4 mapping a capture at table angle ``angle_deg`` into the camera frame at angle 0."""
        o2c = self.calibration.object_to_camera
        return o2c @ rot_z(-angle_deg) @ np.linalg.inv(o2c)

    @cached_property
    def _cad_scene(self):
        V, F = self.reference_mesh
        return make_scene([(V, F)])

    def part_of(self, points_ref: np.ndarray) -> np.ndarray:
        """Part id (K,) of the nearest CAD triangle to each reference point (K, 3)."""
        import open3d as o3d

        q = o3d.core.Tensor(np.asarray(points_ref, np.float32).reshape(-1, 3))
        prim = self._cad_scene.compute_closest_points(q)["primitive_ids"].numpy().astype(np.int64)
        return self.reference_part_ids[prim]

    def deform(self, points_ref: np.ndarray) -> np.ndarray:
        """True deformed position (K, 3) of points on the CAD surface (K, 3), reference frame, mm.
        The part (hence the deformation rule) is that of the nearest CAD triangle."""
        parts = self.part_of(points_ref)
        kinds = np.asarray(self.part_kinds)[parts]
        E = self.canonical_to_reference
        p = apply(np.linalg.inv(E), points_ref)
        return apply(E, self.deformation.apply(p, kinds, parts))


def _visibility(scene, points_obj: np.ndarray, angles, camera_to_object: np.ndarray,
                camera: CameraModel, config: SimConfig, fixture_id: int | None = None):
    """(N, n_views) bool: point in the image, first surface hit along its ray, not grazing; and
    (N, n_views) bool: in the image, its ray first hits the fixture (geometry ``fixture_id``)."""
    out = np.zeros((len(points_obj), len(angles)), bool)
    blocked = np.zeros_like(out)
    o2c = np.linalg.inv(camera_to_object)
    cos_max = np.cos(np.radians(config.dropout_end_deg))
    for j, a in enumerate(angles):
        c2s = rot_z(-a) @ camera_to_object
        o = c2s[:3, 3]
        p_cam = apply(o2c @ rot_z(a), points_obj)
        d = points_obj - o
        dist = np.linalg.norm(d, axis=1)
        d = d / dist[:, None]
        hit = cast(scene, o, d)
        cosi = np.abs(np.einsum("ij,ij->i", hit["normal"], d))
        inside = camera.in_image(p_cam)
        out[:, j] = inside & (hit["geometry"] == 0) & (hit["t"] > dist - 0.3) & (cosi > cos_max)
        if fixture_id is not None:
            blocked[:, j] = inside & (hit["geometry"] == fixture_id) & (hit["t"] < dist + 0.3)
    return out, blocked


def simulate_case(seed: int = 0, module: ModuleSpec | None = None, config: SimConfig | None = None, *,
                  kind: str | None = None, n_cells: int | None = None) -> SimCase:
    """Simulate a case: a (drawn) module, deformed, placed on the turntable, captured.

    Parameters
    ----------
    seed : int
        Everything random derives from ``numpy.random.default_rng([seed, stage])``.
    module : ModuleSpec or None
        None: drawn from the seed (``kind`` and ``n_cells`` fix those where given).
    config : SimConfig or None
        None: ``SimConfig()``.
    kind : {"pouch", "prismatic", "cylindrical"} or None (None: pouch or prismatic, from the seed)
    n_cells : int or None

    Returns
    -------
    SimCase
    """
    cfg = config or SimConfig()
    rng = lambda stage: np.random.default_rng([int(seed), stage])  # noqa: E731
    tm = {}
    t0 = time.perf_counter()
    spec = module or ModuleSpec.draw(rng(_MODULE), kind, n_cells)
    if cfg.connector is not None and cfg.connector != spec.connector:
        spec = spec.model_copy(update={"connector": cfg.connector})
    geo = build_module(spec)
    kinds = geo.part_kinds
    deformation = draw_deformation(spec, geo.cell_z, cfg, rng(_DEFORM), geo)
    V_def = deformation.apply(geo.vertices, kinds[geo.vertex_part], geo.vertex_part)
    pkinds = kinds[geo.point_part]
    pts_def = deformation.apply(geo.point_xyz, pkinds, geo.point_part)
    nrm_def = deformation.normals(geo.point_xyz, geo.point_normals, pkinds, geo.point_part)
    fdraw = draw_fixture(cfg, rng(_FIXTURE))
    stand = make_stand(spec, cfg, geo.vertices, fdraw.block_height if has_block(cfg) else 0.0)
    V_stand = apply(stand.canonical_to_stand, V_def)
    lo, hi = V_stand.min(axis=0), V_stand.max(axis=0)
    cell = draw_cell(spec, cfg, rng(_CELL), stand, float(np.hypot(*(hi - lo)[:2])))
    m2o, o2c = cell.canonical_to_object, cell.object_to_camera
    c2o = np.linalg.inv(o2c)
    camera = CameraModel.from_config(cfg)
    fixture, fixture_ids, fixture_names = build_fixture(spec, cfg, fdraw, stand, cell.stand_to_object, V_stand,
                                                        kinds[geo.vertex_part])
    E = random_rigid(rng(_EXPORT), cfg.export_offset_mm) if cfg.export_frame == "random" else np.eye(4)
    r2o = m2o if cfg.export_frame == "canonical" else m2o @ np.linalg.inv(E)
    tm["model"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    meshes = [(apply(m2o, V_def), geo.triangles), table_mesh(cfg)]
    if fixture is not None:
        meshes.append(fixture)
    scene = make_scene(meshes)
    angles = [float(a) for a in np.arange(cfg.n_views) * 360.0 / cfg.n_views]
    rv = rng(_VIEWS)
    views, is_mod, clean, flying, merged = [], [], [], [], []
    for a in angles:
        cap = capture(scene, rot_z(-a) @ c2o, camera, cfg.stride, cfg, rv)
        m = cap.valid
        pts = cap.xyz[m]
        mod = cap.geometry[m] == 0
        views.append((a, io.Cloud(pts)))
        is_mod.append(mod)
        clean.append(cap.clean[m])
        flying.append(cap.flying[m])
        merged.append(apply(o2c @ rot_z(-a) @ c2o, pts[mod]))
    scan = io.Cloud(np.concatenate(merged))
    tm["views"] = time.perf_counter() - t1

    t2 = time.perf_counter()
    p_obj = apply(m2o, pts_def)
    vis_views, blocked = _visibility(scene, p_obj, angles, c2o, camera, cfg, 2 if fixture is not None else None)
    p_cam = apply(o2c, p_obj)
    p_rob = apply(cell.camera_to_robot, p_cam)
    n_obj = apply(m2o, nrm_def, rotate_only=True)
    n_cam = apply(o2c, n_obj, rotate_only=True)
    from scipy.spatial import cKDTree

    support = np.array([len(n) for n in cKDTree(scan.points).query_ball_point(p_cam, SCAN_SUPPORT_RADIUS_MM)])
    truth = Truth(geo.point_ids, p_rob, p_cam, p_obj, vis_views.any(axis=1), vis_views, support,
                  apply(cell.camera_to_robot, n_cam, rotate_only=True), n_cam, n_obj, blocked)
    tm["truth"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    tt = he = None
    if cfg.calibration_captures:
        tt = turntable_scene(o2c, cell.camera_to_robot, camera, cfg, rng(_TURNTABLE))
        he = handeye_scene(o2c, cell.camera_to_robot, camera, cfg, rng(_HANDEYE))
    tm["calibration_captures"] = time.perf_counter() - t3
    tm["total"] = time.perf_counter() - t0

    disp = apply(E, pts_def - geo.point_xyz, rotate_only=True)  # in the reference frame
    variant = {"kind": spec.kind, "orientation": cfg.orientation, "fixture": cfg.fixture if cfg.clamp else "none",
               "export_frame": cfg.export_frame}
    params = {
        "schema": "batloc.simcase/1",
        "seed": int(seed),
        "variant": variant,
        "module": spec.model_dump(),
        "config": cfg.model_dump(),
        "cell_scales": deformation.cell_scales,
        "stack_length_change_mm": deformation.stack_length_change_mm,
        "bulge_mm": {"+x": deformation.bulge[0], "-x": deformation.bulge[1],
                     "+y": deformation.bulge[2], "-y": deformation.bulge[3]},
        "displacement_mm": {pid: {"vector": disp[i], "norm": float(np.linalg.norm(disp[i]))}
                            for i, pid in enumerate(geo.point_ids)},
        "yaw_deg": cell.yaw_deg,
        "offset_mm": {"vector": cell.offset_mm, "norm": float(np.linalg.norm(cell.offset_mm))},
        "camera": {"width": camera.width, "height": camera.height, "fx": camera.fx, "fy": camera.fy,
                   "cx": camera.cx, "cy": camera.cy, "stride": cfg.stride,
                   "elevation_deg": cell.elevation_deg, "working_distance_mm": cell.working_distance_mm},
        "noise": {"depth_noise_mm": cfg.depth_noise_mm, "flying_pixel_fraction": cfg.flying_pixel_fraction,
                  "dropout_deg": [cfg.dropout_start_deg, cfg.dropout_end_deg]},
        "true": {"reference_to_object": r2o, "object_to_camera": o2c, "camera_to_robot": cell.camera_to_robot,
                 "reference_to_camera": o2c @ r2o, "canonical_to_reference": E},
        "fixture": {"parts": list(fixture_names), "base_mm": stand.base_mm,
                    "hidden_support_points": int((~truth.visible & blocked.any(axis=1)).sum())},
        "counts": {"view_points": [len(c) for _, c in views], "view_module_points": [int(m.sum()) for m in is_mod],
                   "scan_points": len(scan), "support_points": len(geo.point_ids),
                   "visible_support_points": int(truth.visible.sum())},
        "timings_s": tm,
    }
    if tt is not None:
        params["calibration_captures"] = {"turntable_board_to_object": tt.board_to_object,
                                          "handeye_board_to_flange": he.board_to_flange,
                                          "stride": cfg.calib_stride}
    log.info("simulated case seed %d: %s, %d cells, %d scan points in %.2f s", seed, spec.kind, spec.n_cells,
             len(scan), tm["total"])
    ex = (lambda p: p) if cfg.export_frame == "canonical" else (lambda p: apply(E, p))  # noqa: E731
    normals = geo.point_normals if cfg.export_frame == "canonical" else apply(E, geo.point_normals, rotate_only=True)
    return SimCase(
        seed=int(seed), config=cfg, module=spec, reference_mesh=(ex(geo.vertices), geo.triangles),
        reference_part_ids=geo.triangle_part, part_names=tuple(p.name for p in geo.parts),
        part_kinds=tuple(p.kind for p in geo.parts), deformed_mesh=(ex(V_def), geo.triangles),
        deformation=deformation,
        points=io.SupportPoints(geo.point_ids, ex(geo.point_xyz), normals, geo.point_paths),
        points_part=geo.point_part, points_deformed=ex(pts_def), reference_to_object=r2o,
        calibration=io.Calibration(cell.camera_to_robot, o2c), camera=camera, views=views,
        view_is_module=is_mod, view_clean=clean, view_flying=flying, scan=scan, truth=truth, params=params,
        turntable_captures=tt, handeye_captures=he, timings_s=tm, canonical_to_reference=E,
        fixture_mesh=fixture, fixture_part_ids=fixture_ids, fixture_part_names=fixture_names)


def small_case(seed: int = 0, kind: str | None = "pouch", *, stride: int = 8, **config) -> SimCase:
    """A quick case for tests (< 1 s): coarse camera stride, no calibration captures.

    ``config`` overrides further :class:`SimConfig` fields.
    """
    cfg = SimConfig(**{"stride": stride, "calibration_captures": False, **config})
    return simulate_case(seed, None, cfg, kind=kind)


def write_case(case: SimCase, out_dir: str | Path) -> Path:
    """Write ``case`` in the contract's ``batloc simulate`` layout (every file atomically).

    ``reference.stl``, ``points.csv``, ``views/``, ``scan.ply``, ``calibration.json``,
    ``calibration_captures/turntable/`` and ``calibration_captures/handeye/`` (when the case has
    them), ``fixture.stl`` (object frame; when the cell holds the module with a fixture),
    ``truth.csv``, ``case.json`` (written last).

    Returns
    -------
    Path : the output folder
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    io.write_mesh(out / "reference.stl", *case.reference_mesh)
    io.write_points(out / "points.csv", case.points)
    io.write_views(out / "views", case.views)
    io.write_cloud(out / "scan.ply", case.scan)
    io.write_calibration(out / "calibration.json", case.calibration)
    if case.fixture_mesh is not None:
        io.write_mesh(out / "fixture.stl", *case.fixture_mesh)
    for name, sc in (("turntable", case.turntable_captures), ("handeye", case.handeye_captures)):
        if sc is not None:
            io.write_captures(out / "calibration_captures" / name, sc.board, sc.captures,
                              angles_deg=sc.angles_deg, flange_to_robot=sc.flange_to_robot)
    t = case.truth
    rows = [TRUTH_HEADER] + [
        ",".join([pid] + [f"{v:.6f}" for v in (*t.robot[i], *t.camera[i], *t.object[i])]
                 + [f"{v:.9f}" for v in (*t.normal_robot[i], *t.normal_camera[i], *t.normal_object[i])])
        for i, pid in enumerate(t.ids)]
    io.write_text_atomic(out / "truth.csv", "\n".join(rows) + "\n")
    params = dict(case.params)
    params["visible"] = {pid: bool(v) for pid, v in zip(t.ids, t.visible)}
    params[f"scan_points_within_{SCAN_SUPPORT_RADIUS_MM:g}mm"] = {pid: int(n) for pid, n in zip(t.ids, t.scan_support)}
    io.write_json_atomic(out / "case.json", params)
    return out
