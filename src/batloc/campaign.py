"""Fault campaigns at scale (issue 16): many twin cases, run on Dask, scored against truth.

A campaign is ``n_cases`` twin cases drawn from a declared distribution (:func:`draw_case`):
four module types (a plant has a few, each with its CAD reference made once and cached), the
real cell's variants (fixture, CAD export frame, stack horizontal), deformation (stack change up
to ~2 cm), depth noise 1-3x nominal, 1-5 % flying pixels, up to two missing views, and a share
of deliberately wrong inputs (:data:`BAD_KINDS`). Each case is fully determined by two integers,
the campaign seed and the case index, so the workers draw and simulate their own cases: nothing
but ``(seed, index)`` is shipped.

:func:`run_case` runs :func:`batloc.pipeline.localize` on one case and scores it (robot frame,
:data:`TOL_MM` on every point the result calls ``ok``). Verdicts (:data:`VERDICTS`):

- ``correct``: good input, status ``ok``, every point within tolerance;
- ``partial``: good input, status ``partial``, every ``ok`` point within tolerance;
- ``rejected``: good input, rejected by a module gate or refused as bad input (``InputError``);
- ``silently_wrong``: some point the result calls ``ok`` is beyond tolerance (good or wrong
  input; for a reference of another module type no point can be right). The goal is zero;
- ``wrong_input_rejected``: a deliberately wrong input, rejected or refused;
- ``wrong_input_accepted``: a wrong input accepted, yet every ``ok`` point within tolerance
  (e.g. a partial scan that was enough): not dangerous, counted apart;
- ``error``: the case raised (or its worker died more often than Dask allows); the record
  carries the message. A campaign never stops for one case.

:func:`run_campaign` runs the cases on a Dask ``LocalCluster`` (this machine, 127.0.0.1 only)
or on a running scheduler, and streams one JSON record a line into the output file as each case
finishes (flushed and fsynced). Rerunning with the same file resumes: the records there are kept
(a truncated last line is dropped) and only the missing indices run. docs/campaign.md has the
record format.
"""
from __future__ import annotations

import json
import logging
import os
import socket
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from .errors import InputError

__all__ = ["SCHEMA", "TOL_MM", "BAD_KINDS", "BAD_FRACTION", "CYLINDRICAL_FRACTION", "DESIGN_FRACTION", "VERDICTS",
           "MODULE_TYPES",
           "CaseSpec", "draw_case", "simulate_spec",
           "run_case", "verdict", "tally", "read_records", "local_cluster", "run_campaign", "CampaignSummary"]

log = logging.getLogger(__name__)

SCHEMA = "batloc.campaign/1"
#: Tolerance on every support point the result calls ``ok`` (mm, robot frame).
TOL_MM = 2.0
#: Deliberately wrong inputs: a reference of another module type, a scan of the turntable only,
#: a one-sided partial scan (two views), a wrong turntable calibration (2 deg, 5 mm).
BAD_KINDS = ("wrong_module", "turntable_only", "partial_scan", "wrong_calibration")
#: Share of cases with a wrong input.
BAD_FRACTION = 0.2
VERDICTS = ("correct", "partial", "rejected", "silently_wrong", "wrong_input_rejected", "wrong_input_accepted",
            "error")
#: The plant's module types: (name, kind, number of cells, further ModuleSpec fields). The first
#: four are drawn uniformly; the cylindrical one replaces a case's draw with probability
#: ``cylindrical_fraction`` (added in the seventh session, after the others, so that every case
#: it does not replace is drawn as before). Its rows look the same turned over (refused as
#: ambiguous without --reference-up, rightly); it has a sense-line connector on one end plate,
#: as real modules do, so that the campaign, which finds the up direction, can tell.
MODULE_TYPES = (("pouch12", "pouch", 12, {}), ("pouch10_w280", "pouch", 10, {"cell_width_mm": 280.0}),
                ("prismatic8", "prismatic", 8, {}), ("prismatic6_w140", "prismatic", 6, {"cell_width_mm": 140.0}),
                ("cylindrical8", "cylindrical", 8, {"connector": True}))
_UNIFORM_TYPES = 4
#: Share of cases whose module is the cylindrical-cell one (0 reproduces campaigns recorded before it).
CYLINDRICAL_FRACTION = 0.15
#: Share of cases whose module is a design drawn for the case (:meth:`batloc.sim.ModuleSpec.draw`:
#: pouch or prismatic, any cell count the twin draws, odd ones included, sizes +-5 %), as
#: ``batloc simulate`` draws one, instead of one of the plant's module types (added in the
#: seventeenth session, drawn last: 0 reproduces campaigns recorded before it). Every module type
#: has an even cell count; an odd one can look the same upside down but for a few features, and
#: ``batloc simulate --seed 1`` (11 prismatic cells) was accepted 235-336 mm off.
DESIGN_FRACTION = 0.3
N_VIEWS = 8
#: Camera pixel stride of the views: the campaign's (as bench/fault_campaign.py) and ``small=True``'s (tests).
STRIDE, SMALL_STRIDE = 3, 8
#: Worker processes: one thread each, so K workers use K cores (numba and OpenMP included).
WORKER_ENV = {"OMP_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "NUMBA_THREADING_LAYER": "omp",
              "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class CaseSpec:
    """One drawn case: everything random about it, from ``(seed, index)`` (:func:`draw_case`)."""

    seed: int                 # the campaign's seed
    index: int                # the case's index in the campaign
    sim_seed: int             # the twin's seed (module deformation, placement, camera, noise)
    module_type: int          # index into MODULE_TYPES
    swelling_bias: float      # mean cell thickness change, in units of the tolerance
    depth_noise_mm: float     # depth noise sigma along the ray at normal incidence (mm)
    flying_pixel_fraction: float
    dropped_views: tuple[int, ...]  # indices of the turntable views missing from the scan
    orientation: str
    fixture: str
    export_frame: str
    fixture_given: bool       # the fixture mesh is given to localize (``--fixture``)
    bad_input: str            # "none" or one of BAD_KINDS
    wrong_module_type: int | None  # bad_input == "wrong_module": the reference's module type
    design: int | None = None  # the module is ModuleSpec.draw(default_rng(design)), not module_type's

    @property
    def kind(self) -> str:
        return self.module_spec().kind

    def module_spec(self):
        """The module's :class:`batloc.sim.ModuleSpec` (the drawn design's, or the module type's)."""
        import numpy as np

        from .sim import ModuleSpec

        if self.design is not None:
            return ModuleSpec.draw(np.random.default_rng([int(self.design)]))
        return _module_spec(self.module_type)

    @property
    def module(self) -> str:
        """The module type's name, or ``drawn_<kind><cells>`` for a drawn design."""
        if self.design is None:
            return MODULE_TYPES[self.module_type][0]
        m = self.module_spec()
        return f"drawn_{m.kind}{m.n_cells}"

    @property
    def variant(self) -> str:
        """The twin variant's name, ``kind_orientation_fixture_frame`` (as :class:`batloc.sim.Variant`)."""
        return f"{self.kind}_{self.orientation}_{self.fixture}_{self.export_frame}"

    def describe(self) -> dict:
        """The spec as a JSON-able dict (with ``kind``, ``variant`` and the module type's name)."""
        d = asdict(self)
        d["dropped_views"] = list(self.dropped_views)
        d.update(kind=self.kind, variant=self.variant, module=self.module)
        return d


def draw_case(seed: int, index: int, *, bad_fraction: float = BAD_FRACTION,
              cylindrical_fraction: float = CYLINDRICAL_FRACTION, design_fraction: float = DESIGN_FRACTION) -> CaseSpec:
    """Draw case ``index`` of campaign ``seed``: the same two integers give the same case anywhere.

    Parameters
    ----------
    seed, index : int
        Non-negative; the case's random stream is ``numpy.random.default_rng([seed, index])``.
    bad_fraction : float
        Probability (0-1) that the case gets a deliberately wrong input.
    cylindrical_fraction : float
        Probability (0-1) that the module is the cylindrical-cell one (drawn after everything
        else: with 0, every case is the one drawn before this family existed).
    design_fraction : float
        Probability (0-1) that the module is a design drawn for the case (:data:`DESIGN_FRACTION`;
        drawn after everything else: with 0, every case is the one drawn before designs were).

    Returns
    -------
    CaseSpec
    """
    import numpy as np

    from .sim._variants import FIXTURES

    if int(seed) < 0 or int(index) < 0:
        raise InputError(None, f"campaign seed and case index must be >= 0, not {seed}, {index}")
    for name, v in (("bad_fraction", bad_fraction), ("cylindrical_fraction", cylindrical_fraction),
                    ("design_fraction", design_fraction)):
        if not 0.0 <= v <= 1.0:
            raise InputError(None, f"{name} must be within 0-1, not {v}")
    rng = np.random.default_rng([int(seed), int(index)])
    n_types = _UNIFORM_TYPES
    mt = int(rng.integers(n_types))
    swelling = float(rng.uniform(-0.2, 0.9))
    noise = float(0.1 * rng.uniform(1.0, 3.0))
    flying = float(rng.uniform(0.01, 0.05))
    n_missing = int(rng.choice([0, 0, 0, 1, 2]))
    dropped = tuple(sorted(int(k) for k in rng.choice(N_VIEWS, size=n_missing, replace=False)))
    bad = str(rng.choice(BAD_KINDS)) if rng.random() < bad_fraction else "none"
    other = (mt + 1 + int(rng.integers(n_types - 1))) % n_types
    orientation, fixture, frame, given = "vertical", "posts", "canonical", False
    if rng.random() < 0.5:  # a real cell's variant (issue 12)
        fixture = str(FIXTURES[int(rng.integers(len(FIXTURES)))])
        frame = "random" if rng.random() < 0.5 else "canonical"
        orientation = "horizontal" if rng.random() < 0.25 else "vertical"
        given = bool(rng.random() < 0.5)
    sim_seed = int(rng.integers(2**31 - 1))
    if rng.random() < cylindrical_fraction:
        mt = len(MODULE_TYPES) - 1  # "other" (a wrong module's reference) is then any of the first four
    design = int(rng.integers(2**31 - 1)) if rng.random() < design_fraction else None
    return CaseSpec(int(seed), int(index), sim_seed, mt, swelling, noise, flying, dropped,
                    orientation, fixture, frame, given, bad, other if bad == "wrong_module" else None, design)


def _module_spec(module_type: int):
    from .sim import ModuleSpec

    _, kind, n_cells, kw = MODULE_TYPES[module_type]
    return getattr(ModuleSpec, kind)(n_cells, **kw)


def verdict(bad_input: str, status: str, ok, errors_mm) -> str:
    """The case's verdict (see :data:`VERDICTS`) from its outcome.

    Parameters
    ----------
    bad_input : str
        ``"none"`` or one of :data:`BAD_KINDS`.
    status : str
        ``ok``, ``partial``, ``rejected`` or ``input_error`` (refused by an ``InputError``).
    ok : array-like of bool, shape (K,)
        The points the result calls ``ok``.
    errors_mm : array-like of float, shape (K,)
        Their errors against truth (robot frame, mm; ``inf`` or NaN where no answer can be right).
    """
    import numpy as np

    if status in ("rejected", "input_error"):
        return "rejected" if bad_input == "none" else "wrong_input_rejected"
    err = np.asarray(errors_mm, float)[np.asarray(ok, bool)]
    if np.any(~(err <= TOL_MM)):  # NaN and inf count as wrong
        return "silently_wrong"
    if bad_input != "none":
        return "wrong_input_accepted"
    return "correct" if status == "ok" else "partial"


def _finite(x, nd: int = 4):
    """A float rounded for JSON, or None where it is not finite."""
    import math

    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def simulate_spec(spec: CaseSpec, *, small: bool = False):
    """The twin case ``spec`` describes (all its views; ``spec.dropped_views`` are the caller's to
    leave out), as :func:`run_case` simulates it: a :class:`batloc.sim.SimCase`.

    ``small``: the coarse camera stride of the tests."""
    from .sim import SimConfig, simulate_case

    cfg = SimConfig(calibration_captures=False, stride=SMALL_STRIDE if small else STRIDE, n_views=N_VIEWS,
                    swelling_bias=spec.swelling_bias, depth_noise_mm=spec.depth_noise_mm,
                    flying_pixel_fraction=spec.flying_pixel_fraction, orientation=spec.orientation,
                    fixture=spec.fixture, export_frame=spec.export_frame)
    return simulate_case(spec.sim_seed, module=spec.module_spec(), config=cfg)


def run_case(spec: CaseSpec, *, preset: str = "B", cache_dir: str | Path | None = None, small: bool = False,
             up_given: bool = True) -> dict:
    """Simulate, localize and score one case.

    Parameters
    ----------
    spec : CaseSpec
    preset : str
        Pipeline preset.
    cache_dir : str or Path, optional
        Reference cache shared by the workers (default :func:`batloc.reference.default_cache_dir`).
    small : bool
        Coarse camera stride (tests): quicker, less accurate.
    up_given : bool
        The up direction is given (``with_reference_up``), as a cell that knows how it loads its
        modules; False: the placement is found (``batloc localize`` without ``--reference-up``).

    Returns
    -------
    dict
        The JSON-able record (docs/campaign.md): the spec, ``status``, per-point ``errors_mm``,
        ``point_ok`` and ``sigma_mm``, ``verdict``, ``timings_s``. Raises where the case cannot
        be run (the campaign turns that into an ``error`` record).
    """
    import numpy as np

    from .config import get_preset, with_reference_up
    from .evaluate import Truth, point_errors
    from .io import Calibration
    from .pipeline import localize
    from .reference import build_reference, default_cache_dir
    from .sim import SimConfig, simulate_case
    from .transforms import make_transform

    t0 = time.perf_counter()
    rec = _base_record(spec, preset, small, up_given)
    case = simulate_spec(spec, small=small)
    t_sim = time.perf_counter()
    cfg = get_preset(preset)
    if up_given:
        cfg = with_reference_up(cfg, np.asarray(case.reference_to_object)[:3, :3].T @ [0.0, 0.0, 1.0])
    if spec.bad_input == "wrong_module":  # the CAD of another module type (its canonical frame)
        other = simulate_case(0, module=_module_spec(spec.wrong_module_type),
                              config=SimConfig(calibration_captures=False, stride=SMALL_STRIDE, n_views=1))
        ref_mesh, pts = other.reference_mesh, other.points
    else:
        ref_mesh, pts = case.reference_mesh, case.points
    ref = build_reference(ref_mesh, cfg.reference, cache_dir=cache_dir if cache_dir is not None
                          else default_cache_dir())
    t_ref = time.perf_counter()
    keep = [k for k in range(len(case.views)) if k not in spec.dropped_views]
    views = [case.views[k] for k in keep]
    calib = case.calibration
    if spec.bad_input == "turntable_only":
        views = [(a, c.subset(~case.view_is_module[k])) for (a, c), k in zip(views, keep)]
    elif spec.bad_input == "partial_scan":
        views = views[:2]
    elif spec.bad_input == "wrong_calibration":
        from scipy.spatial.transform import Rotation

        d = make_transform(Rotation.from_rotvec(np.deg2rad(2.0) * np.array([1.0, 0.0, 0.0])).as_matrix(),
                           [0.0, 5.0, 0.0])
        calib = Calibration(calib.camera_to_robot, calib.object_to_camera @ d)
    rec.update(stack_change_mm=_finite(case.params["stack_length_change_mm"]), n_views=len(views))
    fixture = case.fixture_mesh if spec.fixture_given else None
    try:
        res = localize(ref, pts, views=views, calibration=calib, config=cfg, fixture=fixture)
    except InputError as e:
        t_end = time.perf_counter()
        rec.update(status="input_error", reasons=[str(e)], verdict=verdict(spec.bad_input, "input_error", [], []),
                   timings_s=_timings(t0, t_sim, t_ref, t_end, {}))
        return rec
    t_end = time.perf_counter()
    if spec.bad_input == "wrong_module":
        err = np.full(len(pts), np.inf)  # no answer can be right for a reference of another module
    else:
        err = point_errors(res, Truth(case.truth.ids, {"robot": case.truth.robot}), "robot",
                           estimated=True).errors_mm
    ok = res.points.ok if res.status != "rejected" else np.zeros(len(err), bool)
    gates = res.quality.get("gates") or {}
    rec.update(
        status=res.status, reasons=list(res.reasons), tripped=[k for k, v in gates.items() if not v["ok"]],
        n_points=int(len(err)), n_ok=int(ok.sum()),
        max_ok_error_mm=_finite(np.max(err[ok])) if ok.any() else None,
        median_ok_error_mm=_finite(np.median(err[ok])) if ok.any() else None,
        point_ids=list(res.points.ids), point_ok=[bool(v) for v in ok], point_status=list(res.points.status),
        errors_mm=[_finite(v) for v in err], sigma_mm=[_finite(v) for v in res.points.sigma_mm],
        contact_distance_mm=[None if pp.get("contact_distance_mm") is None else _finite(pp["contact_distance_mm"])
                             for pp in res.quality.get("per_point", ())],
        quality={k: _finite(v, 6) for k, v in res.quality.items()
                 if isinstance(v, (int, float)) and not isinstance(v, bool)},
        gate_values={k: _finite(v["value"], 6) for k, v in gates.items()
                     if isinstance(v.get("value"), (int, float)) and not isinstance(v.get("value"), bool)},
        # which pose the deformed check kept ("chosen", a rival's name; None where it did not run):
        # a string, so not among the numeric quality figures
        decided_on_deformed=res.quality.get("decided_on_deformed"),
        verdict=verdict(spec.bad_input, res.status, ok, err),
        timings_s=_timings(t0, t_sim, t_ref, t_end, res.timings_s))
    return rec


def _base_record(spec: CaseSpec, preset: str, small: bool, up_given: bool = True) -> dict:
    return {"schema": SCHEMA, **spec.describe(), "preset": preset.upper(), "small": bool(small),
            "up_given": bool(up_given),
            "worker": f"{socket.gethostname()}:{os.getpid()}"}


def _timings(t0, t_sim, t_ref, t_end, pipeline: dict) -> dict:
    out = {"simulate": t_sim - t0, "reference": t_ref - t_sim, "localize": t_end - t_ref,
           "total": time.perf_counter() - t0}
    out.update({f"pipeline_{k}": v for k, v in pipeline.items()})
    return {k: round(float(v), 4) for k, v in out.items()}


def error_record(spec: CaseSpec, preset: str, small: bool, message: str, up_given: bool = True) -> dict:
    """The record of a case that raised (or whose worker kept dying): verdict ``error``."""
    rec = _base_record(spec, preset, small, up_given)
    rec.update(status="error", verdict="error", error=message, reasons=[message])
    rec.pop("worker")
    return rec


def _case_task(seed: int, index: int, options: dict, case_fn: Callable | None) -> dict:
    """What a worker runs: draw case ``index`` of campaign ``seed`` and run it."""
    spec = draw_case(seed, index, bad_fraction=options["bad_fraction"],
                     cylindrical_fraction=options["cylindrical_fraction"],
                     design_fraction=options.get("design_fraction", DESIGN_FRACTION))
    return (case_fn or run_case)(spec, preset=options["preset"], cache_dir=options["cache_dir"],
                                 small=options["small"], up_given=options["up_given"])


def tally(records) -> dict[str, int]:
    """Count of each verdict (every one of :data:`VERDICTS`, in that order), one per case index."""
    seen: dict[int, str] = {}
    for r in records:
        seen.setdefault(int(r["index"]), r.get("verdict", "error"))
    out = dict.fromkeys(VERDICTS, 0)
    for v in seen.values():
        out[v] = out.get(v, 0) + 1
    return out


def read_records(path: str | Path, *, repair: bool = False) -> list[dict]:
    """The campaign records in a JSON-lines file (empty when it does not exist).

    A truncated or unreadable last line (a campaign killed while writing it) is dropped, and with
    ``repair`` cut from the file, so that the next record starts on a line of its own. An
    unreadable line before the last is an ``InputError``.
    """
    path = Path(path)
    if not path.exists():
        return []
    if not path.is_file():
        raise InputError(path, "campaign output is not a file")
    data = path.read_bytes()
    records, good_end, pos = [], 0, 0
    lines = data.split(b"\n")
    for n, line in enumerate(lines, 1):
        end = pos + len(line) + 1
        if line.strip():
            try:
                rec = json.loads(line)
                if not isinstance(rec, dict) or "index" not in rec or "seed" not in rec:
                    raise ValueError("not a campaign record")
                complete = end <= len(data)  # the line has its newline
            except ValueError:
                rec, complete = None, False
            if not complete:
                if any(rest.strip() for rest in lines[n:]):
                    raise InputError(path, f"line {n} is not a campaign record (JSON with seed and index)")
                break
            records.append(rec)
        good_end = min(end, len(data))
        pos = end
    if repair and good_end < len(data):
        log.warning("%s: dropping a truncated last line (%d bytes)", path, len(data) - good_end)
        with open(path, "r+b") as fh:
            fh.truncate(good_end)
            fh.flush()
            os.fsync(fh.fileno())
    return records


def available_cores() -> int:
    """Cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def local_cluster(n_workers: int | None = None, **kwargs):
    """A Dask ``LocalCluster`` on this machine: 127.0.0.1 only, worker processes of one thread
    each (:data:`WORKER_ENV`), ``n_workers`` (default: the cores) of them, no dashboard."""
    from distributed import LocalCluster

    opts = dict(n_workers=n_workers or available_cores(), threads_per_worker=1, processes=True, host="127.0.0.1",
                dashboard_address=None, silence_logs=logging.ERROR, env=dict(WORKER_ENV))
    opts.update(kwargs)
    return LocalCluster(**opts)


@dataclass(frozen=True)
class CampaignSummary:
    """What :func:`run_campaign` did: the tally over ``range(n_cases)``, how many cases ran now."""

    path: Path
    n_cases: int
    n_resumed: int        # records already in the file (not rerun)
    n_run: int            # cases run by this call
    tally: dict
    wall_s: float


def _check_compatible(path: Path, records: list[dict], seed: int, preset: str, small: bool,
                      up_given: bool = True, draw: dict | None = None) -> None:
    def words(small_, up_):
        return f"{' (small)' if small_ else ''}{'' if up_ else ' (placement found)'}"

    for r in records:
        theirs = (r.get("seed"), str(r.get("preset", "")).upper(), bool(r.get("small", False)),
                  bool(r.get("up_given", True)))
        if theirs != (seed, preset, small, up_given):
            raise InputError(path, f"holds a campaign with seed {theirs[0]}, preset {theirs[1]}"
                             f"{words(theirs[2], theirs[3])}, not seed {seed}, preset {preset}"
                             f"{words(small, up_given)}: give another output file to start a new one")
    for r in records if draw is not None else ():
        if "module" in r and "index" in r and draw_case(seed, int(r["index"]), **draw).module != r["module"]:
            raise InputError(path, f"case {r['index']} there is a {r['module']} module, drawn with other draw "
                             f"options than {draw} (campaigns before the cylindrical family: "
                             "--cylindrical-fraction 0; before drawn designs: --design-fraction 0): give the "
                             "same options or another output file")


def _append(path: Path, rec: dict) -> None:
    """One record a line, on disk before the next case is counted. The file is opened for each
    record: whatever replaced it meanwhile (an editor, a ``git stash``) gets the record, where a
    handle kept open would write on into the replaced file, lost once the campaign ends."""
    with open(path, "a") as fh:
        fh.write(json.dumps(rec, allow_nan=False, separators=(",", ":")) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def run_campaign(n_cases: int, seed: int, out_path: str | Path, *, workers: int | None = None,
                 scheduler: str | None = None, preset: str = "B", on_result: Callable | None = None,
                 small: bool = False, cache_dir: str | Path | None = None, bad_fraction: float = BAD_FRACTION,
                 retries: int = 1, case_fn: Callable | None = None, up_given: bool = True,
                 cylindrical_fraction: float = CYLINDRICAL_FRACTION,
                 design_fraction: float = DESIGN_FRACTION) -> CampaignSummary:
    """Run (or resume) a campaign of ``n_cases`` cases on Dask, one JSON record a line in ``out_path``.

    Parameters
    ----------
    n_cases : int
        Cases ``0 .. n_cases - 1`` of the campaign.
    seed : int
        The campaign's seed (>= 0): with the index, it determines each case (:func:`draw_case`).
    out_path : str or Path
        JSON-lines output. Records already there (same seed, preset and ``small``) are kept and
        their indices not rerun; a truncated last line is cut. Locked while the campaign runs.
    workers : int, optional
        Worker processes of a LocalCluster (default: this machine's cores).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler instead (its workers need batloc).
    preset : str
    on_result : callable, optional
        ``on_result(record, tally, done, total)``: called once before any case runs with
        ``record=None`` (``done`` counting the resumed records), then after each record is written.
    small : bool
        Coarse camera stride (tests).
    cache_dir : str or Path, optional
        Reference cache the workers share (default: :func:`batloc.reference.default_cache_dir`, on
        each worker's machine).
    bad_fraction : float
        Share of cases with a deliberately wrong input.
    retries : int
        Dask retries of a case that raised (a worker that dies is retried by the scheduler up to
        its ``distributed.scheduler.allowed-failures``, 3 by default).
    case_fn : callable, optional
        Replaces :func:`run_case` on the workers (tests); same signature.
    up_given : bool
        Give each case's up direction (default), or let the pipeline find the placement.
    cylindrical_fraction : float
        Share of cases with the cylindrical-cell module (:func:`draw_case`).
    design_fraction : float
        Share of cases with a module design drawn for the case (:func:`draw_case`).

    Returns
    -------
    CampaignSummary
    """
    from .config import get_preset
    from .io import output_lock

    if int(n_cases) < 1:
        raise InputError(None, f"the number of cases must be >= 1, not {n_cases}")
    if int(seed) < 0:
        raise InputError(None, f"the campaign seed must be >= 0, not {seed}")
    if workers is not None and scheduler is not None:
        raise InputError(None, "give either workers (a local cluster) or a scheduler address, not both")
    if workers is not None and int(workers) < 1:
        raise InputError(None, f"workers must be >= 1, not {workers}")
    for name, v in (("bad_fraction", bad_fraction), ("cylindrical_fraction", cylindrical_fraction),
                    ("design_fraction", design_fraction)):
        if not 0.0 <= v <= 1.0:
            raise InputError(None, f"{name} must be within 0-1, not {v}")
    preset = get_preset(preset).name
    draw = {"bad_fraction": float(bad_fraction), "cylindrical_fraction": float(cylindrical_fraction),
            "design_fraction": float(design_fraction)}
    try:
        from distributed import Client, as_completed
    except ModuleNotFoundError as e:
        raise InputError(None, f"campaigns need Dask ({e.name} is missing): pip install 'batloc[campaign]'") from None
    out = Path(out_path)
    t0 = time.perf_counter()
    with output_lock(out):
        records = read_records(out, repair=True)
        _check_compatible(out, records, int(seed), preset, bool(small), bool(up_given), draw)
        done = {int(r["index"]) for r in records}
        todo = [i for i in range(int(n_cases)) if i not in done]
        in_range = [r for r in records if int(r["index"]) < n_cases]
        counts = tally(in_range)
        n_done = sum(counts.values())
        if on_result is not None:
            on_result(None, dict(counts), n_done, int(n_cases))
        if todo:
            options = {"preset": preset, "small": bool(small), **draw,
                       "up_given": bool(up_given),
                       "cache_dir": None if cache_dir is None else str(cache_dir)}
            cluster = None if scheduler is not None else local_cluster(workers)
            try:
                with Client(scheduler if scheduler is not None else cluster) as client:
                    tag = uuid.uuid4().hex[:8]
                    futures = {client.submit(_case_task, int(seed), i, options, case_fn, retries=int(retries),
                                             key=f"batloc-case-{seed}-{i}-{tag}"): i for i in todo}
                    for fut in as_completed(futures):
                        i = futures[fut]
                        if fut.status == "error":
                            exc = fut.exception()
                            rec = error_record(draw_case(seed, i, **draw), preset, small,
                                               f"{type(exc).__name__}: {exc}", bool(up_given))
                        elif fut.status == "finished":
                            rec = fut.result()
                        else:  # cancelled: the scheduler is gone; what is written stays, rerun to resume
                            raise RuntimeError(f"case {i} was {fut.status} (scheduler lost?); rerun the campaign "
                                               "with the same output file to resume")
                        fut.release()
                        _append(out, rec)
                        counts[rec["verdict"]] = counts.get(rec["verdict"], 0) + 1
                        n_done += 1
                        if on_result is not None:
                            on_result(rec, dict(counts), n_done, int(n_cases))
            finally:
                if cluster is not None:
                    cluster.close()
    return CampaignSummary(out, int(n_cases), len(in_range), len(todo), counts, time.perf_counter() - t0)


def summary_line(counts: dict[str, Any]) -> str:
    """``correct 12, partial 3, ...``: the tally in one line (verdicts with a count only)."""
    return ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in counts.items() if v) or "no cases"
