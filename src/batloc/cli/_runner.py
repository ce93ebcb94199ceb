"""What ``batloc localize`` and ``batloc demo`` do around :func:`batloc.localize`: read the
inputs, show progress, write the outputs. Library code stays free of I/O and printing."""
from __future__ import annotations

import contextlib
import logging
import sys
import threading
import time
from pathlib import Path

from ._common import console, progress_line, stdout_console

log = logging.getLogger(__name__)

DEFAULT_CACHE = Path.home() / ".cache" / "batloc"

#: A warm-up still running after this many seconds is compiling the kernels: say so.
COMPILE_NOTICE_AFTER_S = 1.0
COMPILE_NOTICE = "compiling kernels (once per install, about 15 s)..."
INTERRUPTED = "batloc: interrupted; nothing written"
NO_ROBOT = "batloc: warning: no camera_to_robot: no robot coordinates (camera and object frames only)"

_STAGE_NAMES = {"preprocessing": "preprocessing views", "merging": "merging", "coarse_registration":
                "coarse registration (FPFH + TEASER++)", "fine_registration": "fine registration (BCPD++)"}


def _stage_status(con):
    """A Rich status line that follows the pipeline's stages on a terminal; without one, one plain
    line per stage (nothing under ``--quiet``)."""
    status = con.status("starting", spinner="dots")

    def on_stage(name: str):
        status.update(_STAGE_NAMES.get(name, name))
        progress_line(con, _STAGE_NAMES.get(name, name))

    return status, on_stage


def warm_up_with_notice(con) -> float:
    """Run :func:`batloc.pipeline.warm_up`; if it is still running after
    :data:`COMPILE_NOTICE_AFTER_S` it is compiling (the first run after an install): say so."""
    from ..pipeline import warm_up

    notice = threading.Timer(COMPILE_NOTICE_AFTER_S, progress_line, (con, COMPILE_NOTICE))
    notice.daemon = True
    notice.start()
    try:
        return warm_up()
    finally:
        notice.cancel()


def timings_table(result):
    from rich.table import Table

    t = Table(title=f"timings (s), preset {result.preset}", show_lines=False)
    for k in ("preprocessing", "merging", "coarse_registration", "fine_registration", "total"):
        t.add_column(k.replace("_registration", ""), justify="right")
    t.add_row(*[f"{result.timings_s.get(k, 0.0):.3f}" for k in
                ("preprocessing", "merging", "coarse_registration", "fine_registration", "total")])
    return t


def localize_with_progress(con, ref, sp, **kwargs):
    """Warm the compiled kernels, then run :func:`batloc.localize` under a status line that follows
    its stages. Returns ``(result, warm_up_seconds)``; the warm-up is not in the result's timings."""
    from ..pipeline import localize

    t_warm = warm_up_with_notice(con)
    status, on_stage = _stage_status(con)
    with status if con.is_terminal and not con.quiet else contextlib.nullcontext():
        result = localize(ref, sp, on_stage=on_stage, **kwargs)
    return result, t_warm


def load_inputs(reference: Path, points: Path, scan: Path | None, views: Path | None,
                calibration: Path | None, cfg, cache: Path | None, fixture: Path | None = None):
    """Read and validate every input file; returns (ReferenceModel, SupportPoints, scan, views, calibration,
    fixture mesh or None)."""
    from .. import io
    from ..errors import InputError
    from ..pipeline import check_points_on_reference
    from ..reference import build_reference

    if (scan is None) == (views is None):
        raise InputError(None, "give exactly one of --scan or --views")
    calib = io.read_calibration(calibration) if calibration is not None else None
    sp = io.read_points(points)
    if cfg.focus.only is not None:  # names not in the file: exit 2 now, before any work
        from ..focus import select_points

        select_points(sp, cfg.focus.only, points)
    scan_cloud = io.read_cloud(scan) if scan is not None else None
    viewset = io.read_views(views) if views is not None else None
    if viewset is not None and (calib is None or calib.object_to_camera is None):
        raise InputError(calibration or views, "merging views needs object_to_camera in a --calibration file "
                         "(run `batloc calibrate turntable`)")
    fix = None
    if fixture is not None:
        if calib is None or calib.object_to_camera is None:
            raise InputError(calibration or fixture, "--fixture is in the object frame: it needs object_to_camera "
                             "in a --calibration file (run `batloc calibrate turntable`)")
        fix = io.read_mesh(fixture)
    kind, data = io.read_reference_input(reference)
    try:
        o2c = None if calib is None else calib.object_to_camera  # crops a scanned reference's background
        ref = build_reference(data, config=cfg.reference, cache_dir=cache or DEFAULT_CACHE, object_to_camera=o2c)
    except InputError as e:
        raise InputError(reference, e.problem) from None
    check_points_on_reference(sp, data, cfg.gates.max_point_offset_mm, points)
    if viewset is not None:  # load all views up front so a bad file fails before any work
        views_loaded = [(a, viewset.load(i)) for i, a in enumerate(viewset.angles_deg)]
    else:
        views_loaded = None
    return ref, sp, scan_cloud, views_loaded, calib, fix


def parse_vector(text: str | None, what: str):
    """``"x,y,z"`` as a tuple of 3 floats (None passes through); InputError otherwise."""
    from ..errors import InputError

    if text is None:
        return None
    try:
        v = tuple(float(x) for x in text.replace(" ", "").split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(abs(x) < float("inf") for x in v) or not any(v):
        raise InputError(None, f"{what} must be three numbers X,Y,Z, not a zero vector (got {text!r})")
    return v


def check_poses_calibration(poses, calibration) -> None:
    """``--poses`` are robot-frame tool poses: refuse them up front without ``camera_to_robot``."""
    from .. import io
    from ..errors import InputError

    if poses is None:
        return
    calib = io.read_calibration(calibration) if calibration is not None else None
    if calib is None or calib.camera_to_robot is None:
        raise InputError(calibration, "--poses writes robot-frame tool poses: the calibration needs camera_to_robot "
                         "(run `batloc calibrate hand-eye`)")


def read_mesh_for_deforming(deformed_mesh, reference):
    """``--deformed-mesh`` carries the reference mesh's vertices: refuse it up front for a point-cloud
    reference or a non-mesh output suffix. Returns the reference's ``(V, F)``, or None without it."""
    from .. import io
    from ..errors import InputError

    if deformed_mesh is None:
        return None
    if Path(deformed_mesh).suffix.lower() not in io.MESH_EXTS:
        raise InputError(deformed_mesh, f"--deformed-mesh writes a mesh: use one of {', '.join(io.MESH_EXTS)}")
    kind, data = io.read_reference_input(reference)
    if kind != "mesh":
        raise InputError(reference, "--deformed-mesh needs a mesh reference (with faces); this is a point cloud, "
                         "which has no triangles to deform")
    return data


def run_localize(*, reference, points, scan, views, calibration, preset, config, stages, table_angle, out,
                 csv, report, cache, quiet, fixture=None, reference_up=None, poses=None, deformed_mesh=None,
                 only=None) -> int:
    """``batloc localize``: a Ctrl-C anywhere leaves no new output and returns 130 with one line."""
    try:
        return _run_localize(reference=reference, points=points, scan=scan, views=views, calibration=calibration,
                             preset=preset, config=config, stages=stages, table_angle=table_angle, out=out, csv=csv,
                             report=report, cache=cache, quiet=quiet, fixture=fixture, reference_up=reference_up,
                             poses=poses, deformed_mesh=deformed_mesh, only=only)
    except KeyboardInterrupt:  # Typer would turn it into a silent exit 130
        print(INTERRUPTED, file=sys.stderr)
        return 130


def _run_localize(*, reference, points, scan, views, calibration, preset, config, stages, table_angle, out,
                  csv, report, cache, quiet, fixture, reference_up, poses, deformed_mesh, only=None) -> int:
    from ..config import load_config
    from ..errors import InputError
    from ..io import output_lock

    check_poses_calibration(poses, calibration)
    ref_mesh = read_mesh_for_deforming(deformed_mesh, reference)
    if preset is not None and config is not None:
        raise InputError(config, "give --preset or --config, not both (a config file may say preset = \"A\")")
    cfg = load_config(config, preset)
    if stages is not None:
        cfg = cfg.model_copy(update={"stages": stages})
    if only is not None:
        from ..focus import parse_selection

        cfg = cfg.model_copy(update={"focus": cfg.focus.model_copy(update={"only": parse_selection(only)})})
    up = parse_vector(reference_up, "--reference-up")
    if up is not None:
        from ..config import with_reference_up

        cfg = with_reference_up(cfg, up)
    con = console(quiet)
    ref, sp, scan_cloud, views_loaded, calib, fix = load_inputs(reference, points, scan, views, calibration, cfg,
                                                                cache, fixture)
    with output_lock(out):  # held from here to the last output: a second run on --out is refused
        if calib is None or calib.camera_to_robot is None:
            print(NO_ROBOT, file=sys.stderr)
        result, t_warm = localize_with_progress(con, ref, sp, scan=scan_cloud, views=views_loaded,
                                                calibration=calib, fixture=fix, config=cfg,
                                                table_angle_deg=table_angle)
        log.info("kernels ready in %.2f s", t_warm)
        progress_line(con, "writing outputs")
        mesh = None
        if ref_mesh is not None:
            from ..deformed import deformed_mesh as carry

            mesh = carry(result, *ref_mesh, calibration=calib)
        n_poses = write_outputs(result, out=out, csv=csv, poses=poses, report=report,
                                deformed_mesh=None if mesh is None else (deformed_mesh, mesh))
    if not quiet:
        so = stdout_console()
        so.print(timings_table(result))
        so.print(status_line(result, out))
        if n_poses is not None:
            so.print(f"{n_poses} tool poses (ok points, robot frame) -> {poses}")
        if mesh is not None:
            so.print(f"deformed mesh, {mesh.frame} frame, {len(mesh.vertices)} vertices -> {deformed_mesh}"
                     + ("" if mesh.deformed else " (rigid stages: placed, not deformed)")
                     + ("" if len(mesh.vertices) else " (rejected: empty)"))
    return result.exit_code


def write_outputs(result, *, out, csv=None, poses=None, report=None, deformed_mesh=None) -> int | None:
    """Write a run's outputs as one unit (:func:`batloc.io.write_together`): the CSV, the tool poses,
    the deformed mesh (``(path, DeformedMesh)``), the report folder, then the result JSON, each
    built aside and moved in only when all are written. Returns the number of tool poses
    written, or None without ``poses``."""
    from ..engagement import write_poses_csv
    from ..io import write_together
    from ..result import write_result, write_result_csv

    n_poses: list[int] = []
    items = []
    if csv is not None:
        items.append((csv, lambda p: write_result_csv(p, result)))
    if poses is not None:
        items.append((poses, lambda p: n_poses.append(write_poses_csv(p, result))))
    if deformed_mesh is not None:
        from ..deformed import write_deformed_mesh

        items.append((deformed_mesh[0], lambda p: write_deformed_mesh(p, deformed_mesh[1])))
    if report is not None:
        from ..report import write_report

        items.append((report, lambda p: write_report(p, result)))
    items.append((out, lambda p: write_result(p, result)))
    write_together(items)
    return n_poses[0] if n_poses else None


def status_line(result, out) -> str:
    """One line: the module's status, how many points are ok, and why not."""
    n = len(result.points.ids)
    if result.status == "ok":
        return f"[green]ok[/green]: {n} support points -> {out}"
    if result.status == "partial":
        n_ok = int(result.points.ok.sum())
        return f"[yellow]partial[/yellow]: {n_ok} of {n} support points ok -> {out}; " + " ".join(result.reasons)
    return "[red]rejected[/red]: " + " ".join(result.reasons)


def run_demo(*, out: Path, seed: int, kind: str, preset: str, quiet: bool) -> int:
    import numpy as np

    from ..config import get_preset, with_reference_up
    from ..evaluate import point_errors, read_truth
    from ..result import write_result
    from ..sim import simulate_case, write_case

    con = console(quiet)
    so = stdout_console()
    out = Path(out)
    t0 = time.perf_counter()
    case = simulate_case(seed=seed, kind=kind)
    case_dir = out / "case"
    write_case(case, case_dir)
    if not quiet:
        so.print(f"simulated a {case.module.kind} module (seed {seed}) in {time.perf_counter() - t0:.1f} s "
                 f"-> {case_dir}")
    cfg = get_preset(preset)
    # the twin's modules are nearly symmetric upside down (identical end plates): like a cell that
    # knows how it loads its modules, the demo says which reference direction points up
    up = np.asarray(case.reference_to_object)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    cfg = with_reference_up(cfg, up)
    if not quiet:
        so.print(f"reference up given as {', '.join(f'{x:.3f}' for x in up)} (how the cell loads this module type; "
                 "`batloc localize --reference-up`)")
    fixture = case_dir / "fixture.stl"
    ref, sp, _, views_loaded, calib, fix = load_inputs(case_dir / "reference.stl", case_dir / "points.csv", None,
                                                       case_dir / "views", case_dir / "calibration.json", cfg,
                                                       out / "cache", fixture if fixture.exists() else None)
    result, t_warm = localize_with_progress(con, ref, sp, views=views_loaded, calibration=calib, fixture=fix,
                                            config=cfg)
    if not quiet:
        so.print(f"compiled kernels ready in {t_warm:.1f} s (once per install; not in the timings)")
    write_result(out / "result.json", result)
    from ..engagement import write_poses_csv

    n_poses = write_poses_csv(out / "poses.csv", result)
    truth = read_truth(case_dir / "truth.csv")
    errs = point_errors(result, truth, "robot") if result.points.robot is not None else None
    from ..report import write_report

    write_report(out / "report", result, truth=truth)
    if not quiet:
        from rich.table import Table

        so.print(timings_table(result))
        if errs is not None:
            t = Table(title="support-point error against truth (robot frame, mm)")
            for c in ("points", "median", "P95", "max"):
                t.add_column(c, justify="right")
            t.add_row(str(len(errs.ids)), f"{errs.median:.2f}", f"{errs.p95:.2f}", f"{errs.max:.2f}")
            so.print(t)
        so.print(status_line(result, out / "result.json"))
        so.print(f"result: {out / 'result.json'}  tool poses ({n_poses}): {out / 'poses.csv'}  "
                 f"report: {out / 'report' / 'index.html'}")
    return result.exit_code
