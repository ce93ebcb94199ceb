"""The cell service's core: module types prepared once, jobs that take views as the table turns.

No network code lives here: :mod:`batloc.service.http` (FastAPI) and
:mod:`batloc.service.opcua` (asyncua) are thin layers over :class:`Service`.

- :class:`ModuleStore`: a module type (reference mesh or scan, support points, optional fixture)
  is uploaded once; its reference cloud is built once, kept in memory and cached on disk under
  ``state_dir`` (``modules/<name>/`` holds the uploads, ``cache/`` the built references), so a
  restarted service finds its module types again.
- :class:`Job`: ``open`` (taking views) -> ``running`` (queued or being localized) -> ``done``
  (a result, whatever its status) or ``failed`` (an error; ``expired`` when never finished).
  Each view is read and checked when it arrives (a garbage or truncated PLY is refused at once,
  the job stays open).
- One worker thread localizes one job at a time (the machine has few cores); at most
  ``max_queued`` jobs wait, further finishes are refused with :class:`Busy`.

Every refusal is a :class:`ServiceError` subclass carrying the HTTP status it maps to and a
one-sentence message.
"""
from __future__ import annotations

import hashlib
import inspect
import json
import logging
import re
import shutil
import tempfile
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import InputError

if TYPE_CHECKING:
    from ..config import PipelineConfig

log = logging.getLogger(__name__)

__all__ = ["ServiceError", "NotFound", "Conflict", "BadRequest", "Unprocessable", "Gone", "Busy",
           "TooLarge", "ServiceLimits", "ModuleType", "ModuleStore", "Job", "Service"]

#: Names of module types: what a cell would call them, safe as a folder name.
NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
REFERENCE_EXTS = (".stl", ".obj", ".ply", ".pcd", ".xyz")
VIEW_EXTS = (".ply", ".pcd", ".xyz")


# --------------------------------------------------------------------------- errors
class ServiceError(Exception):
    """A refused request: ``status`` is the HTTP code it maps to, the message one sentence."""

    status = 400

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


class BadRequest(ServiceError):   # malformed request
    status = 400


class NotFound(ServiceError):     # unknown module type or job
    status = 404


class Conflict(ServiceError):     # a view at an angle already given; a job not open
    status = 409


class Gone(ServiceError):         # a job that expired
    status = 410


class TooLarge(ServiceError):     # an upload over the limits
    status = 413


class Unprocessable(ServiceError):  # well-formed but unusable data (garbage or truncated PLY)
    status = 422


class Busy(ServiceError):         # the queue is full
    status = 503


class _Abandoned(Exception):
    """A speculation gives up: the view set it ran on is no longer the job's."""


def _sentence(e: BaseException) -> str:
    """One line of an exception, without the server's temporary file names."""
    msg = e.problem if isinstance(e, InputError) else str(e)
    return " ".join(msg.split()) or type(e).__name__


# --------------------------------------------------------------------------- limits
@dataclass(frozen=True)
class ServiceLimits:
    """Bounds that keep one client from exhausting the service (bytes, seconds, counts)."""

    max_view_bytes: int = 256 * 2 ** 20
    max_module_bytes: int = 512 * 2 ** 20
    max_views_per_job: int = 72
    job_ttl_s: float = 600.0         # an open job with no new view for this long expires
    max_queued: int = 8              # jobs finished but waiting for the worker
    max_open_jobs: int = 32
    history: int = 50                # finished jobs kept for GET and the operator page
    scene_points: int = 20_000       # points per cloud kept for the operator page's 3D view


# --------------------------------------------------------------------------- module types
@dataclass
class ModuleType:
    """A prepared module type: its inputs as uploaded and the reference clouds built from them."""

    name: str
    kind: str                      # "mesh" or "cloud"
    data: object                   # (V, F) or Cloud, as read
    points: object                 # SupportPoints
    fixture: tuple | None
    reference_file: str
    created: float
    reference_up: tuple | None = None   # how this type stands in the cell, when the cell knows it
    _refs: dict = field(default_factory=dict, repr=False)

    def config(self, cfg):
        """``cfg`` with this type's known up direction (``--reference-up``) where it has one."""
        if self.reference_up is None:
            return cfg
        pl = cfg.reference.placement.model_copy(update={"reference_up": tuple(self.reference_up)})
        return cfg.model_copy(update={"reference": cfg.reference.model_copy(update={"placement": pl})})

    def summary(self, cfg=None) -> dict:
        ref = self._refs.get(_ref_key(cfg)) if cfg is not None else next(iter(self._refs.values()), None)
        return {"name": self.name, "reference": {"kind": self.kind, "file": self.reference_file,
                                                   "points": None if ref is None else int(len(ref))},
                "support_points": int(len(self.points)),
                "paths": sorted({p for p in (self.points.paths or ()) if p}),
                "fixture": self.fixture is not None, "created": self.created,
                "reference_up": None if self.reference_up is None else list(self.reference_up)}


def _ref_key(cfg) -> str:
    return json.dumps(cfg.reference.model_dump(mode="json"), sort_keys=True)


def _read_upload(data: bytes, suffix: str, reader: Callable, what: str, tmp_dir: Path):
    """Run a file reader on uploaded bytes (through a temporary file the server names)."""
    tmp_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.NamedTemporaryFile(dir=tmp_dir, suffix=suffix, delete=True) as f:
        f.write(data)
        f.flush()
        try:
            return reader(Path(f.name))
        except InputError as e:
            raise Unprocessable(f"{what}: {_sentence(e)}") from None
        except (OSError, ValueError, RuntimeError) as e:
            raise Unprocessable(f"{what} could not be read: {_sentence(e)}") from None


class ModuleStore:
    """Module types by name, built once, kept in memory and on disk under ``state_dir``.

    Parameters
    ----------
    state_dir : Path
        ``modules/<name>/`` keeps each type's uploads, ``cache/`` the built reference clouds.
    default_config : PipelineConfig
        Its ``reference`` settings build the reference when a type is prepared.
    """

    def __init__(self, state_dir: Path, default_config):
        self.state_dir = Path(state_dir)
        self.cache_dir = self.state_dir / "cache"
        self.tmp_dir = self.state_dir / "tmp"
        self._cfg = default_config
        self._modules: dict[str, ModuleType] = {}
        self._lock = threading.Lock()

    # ---- preparing
    def prepare(self, name: str, reference: bytes, reference_filename: str, points: bytes,
                fixture: bytes | None = None, fixture_filename: str | None = None,
                reference_up: str | None = None) -> dict:
        """Read, check and build a module type (replacing one of the same name). Returns its summary.

        ``reference_up`` (``"x,y,z"``): the reference direction that points up in this cell, as
        ``batloc localize --reference-up`` takes it; without it the placement is searched."""
        from .. import io
        from ..pipeline import check_points_on_reference

        if not NAME_RE.match(name or ""):
            raise BadRequest(f"module name {name!r} must be 1-64 letters, digits, '_', '-' or '.'")
        ext = Path(reference_filename or "").suffix.lower()
        if ext not in REFERENCE_EXTS:
            raise BadRequest(f"reference file must end in one of {', '.join(REFERENCE_EXTS)}, not {ext or 'nothing'!r}")
        if not reference:
            raise BadRequest("the reference file is empty")
        if not points:
            raise BadRequest("the points file is empty")
        kind, data = _read_upload(reference, ext, io.read_reference_input, "reference", self.tmp_dir)
        sp = _read_upload(points, ".csv", io.read_points, "points", self.tmp_dir)
        fx = None
        fext = None
        if fixture:
            fext = Path(fixture_filename or "fixture.stl").suffix.lower() or ".stl"
            if fext not in (".stl", ".obj", ".ply"):
                raise BadRequest(f"fixture must be a mesh (.stl, .obj or .ply), not {fext!r}")
            fx = _read_upload(fixture, fext, io.read_mesh, "fixture", self.tmp_dir)
        try:
            check_points_on_reference(sp, data, self._cfg.gates.max_point_offset_mm)
        except InputError as e:
            raise Unprocessable(f"points: {_sentence(e)}") from None
        up = None
        if reference_up not in (None, ""):
            from ..cli._runner import parse_vector

            try:
                up = parse_vector(str(reference_up), "reference_up")
            except InputError as e:
                raise BadRequest(_sentence(e)) from None
        m = ModuleType(name, kind, data, sp, fx, f"reference{ext}", time.time(), up)
        self._build(m, m.config(self._cfg))
        # keep the uploads (a restarted service prepares its types again from them, hitting the cache)
        folder = self.state_dir / "modules" / name
        tmp = self.state_dir / "modules" / f".{name}.{uuid.uuid4().hex[:8]}"
        tmp.mkdir(parents=True)
        (tmp / m.reference_file).write_bytes(reference)
        (tmp / "points.csv").write_bytes(points)
        if fx is not None:
            (tmp / f"fixture{fext}").write_bytes(fixture)
        (tmp / "module.json").write_text(json.dumps({"name": name, "reference_file": m.reference_file,
                                                     "created": m.created,
                                                     "reference_up": None if up is None else list(up)}))
        with self._lock:
            if folder.exists():
                shutil.rmtree(folder)
            tmp.rename(folder)
            self._modules[name] = m
        log.info("module type %s prepared (%d support points)", name, len(sp))
        return m.summary(m.config(self._cfg))

    def _build(self, m: ModuleType, cfg):
        from ..reference import build_reference

        key = _ref_key(cfg)
        if key not in m._refs:
            try:
                ref = build_reference(m.data, config=cfg.reference, cache_dir=self.cache_dir)
            except InputError as e:
                raise Unprocessable(f"reference: {_sentence(e)}") from None
            # what every job looks up on the reference alone, built now rather than in a job's latency
            _ = ref.surface_lookup
            if m.points.paths and any(m.points.paths):
                _ = ref.projection_cloud
            m._refs[key] = ref
        return m._refs[key]

    def load_saved(self) -> list[str]:
        """Prepare again every module type saved under ``state_dir`` (references from the disk cache)."""
        root = self.state_dir / "modules"
        names = []
        for folder in sorted(root.glob("*/")) if root.exists() else []:
            meta = folder / "module.json"
            if folder.name.startswith(".") or not meta.exists():
                continue
            try:
                d = json.loads(meta.read_text())
                fixture = next(iter(folder.glob("fixture.*")), None)
                self.prepare(d["name"], (folder / d["reference_file"]).read_bytes(), d["reference_file"],
                             (folder / "points.csv").read_bytes(),
                             fixture.read_bytes() if fixture else None, fixture.name if fixture else None,
                             ",".join(str(x) for x in d["reference_up"]) if d.get("reference_up") else None)
                names.append(d["name"])
            except (ServiceError, OSError, KeyError, ValueError) as e:
                log.warning("saved module type in %s not loaded: %s", folder, e)
        return names

    # ---- using
    def get(self, name: str) -> ModuleType:
        with self._lock:
            m = self._modules.get(name)
        if m is None:
            raise NotFound(f"no module type named {name!r}; prepare it first with PUT /v1/modules/{name}")
        return m

    def reference(self, name: str, cfg):
        """The module type's reference cloud for ``cfg`` (built once per reference configuration)."""
        m = self.get(name)
        return self._build(m, m.config(cfg))

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._modules)


# --------------------------------------------------------------------------- jobs
@dataclass
class Job:
    """One module on the turntable: its views, then its result.

    ``state``: ``open`` -> ``running`` -> ``done`` | ``failed``. ``views`` maps the table
    angle (deg) to the capture (camera frame, mm); they are released once the job has run.
    """

    id: str
    module: str
    config: PipelineConfig
    calibration: object
    table_angle_deg: float
    created: float
    expires_at: float
    state: str = "open"
    views: dict = field(default_factory=dict)
    view_seconds: dict = field(default_factory=dict)   # angle -> seconds to read and check the view
    result: dict | None = None
    error: str | None = None
    error_kind: str | None = None   # "input" (the data), "internal" (a crash), "expired"
    scene: dict | None = None
    timings: dict = field(default_factory=dict)
    future: Future | None = None
    t_finish: float | None = None
    merger: object | None = None     # batloc.acquisition.Merger, fed as views arrive (streaming)
    pending: set = field(default_factory=set)   # angles whose upload is being read
    mode: str = "exact"              # "streaming": localize speculatively before the last view; "exact": not
    expected_views: int = 8          # views the cell sends (the speculation starts at one less)
    spec_state: str | None = None    # None, "queued", "running", "done", "failed", "abandoned", "dropped"
    spec: object | None = None       # the speculative LocalizationResult (views so far)
    spec_views: int = 0              # how many views it saw
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def summary(self) -> dict:
        """What GET /v1/jobs lists: no coordinates."""
        r = self.result or {}
        return {"id": self.id, "module": self.module, "state": self.state, "status": r.get("status"),
                "reasons": list(r.get("reasons", [])) + ([self.error] if self.error else []),
                "preset": self.config.name,
                "views": sorted(self.views) or self.timings.get("angles", []),
                "created": self.created, "timings_s": {**self.timings.get("service", {}),
                                                       **{k: v for k, v in r.get("timings_s", {}).items()
                                                          if isinstance(v, float)}}}

    def public(self) -> dict:
        """GET /v1/jobs/{id}: the state and, once done, the result JSON."""
        d = {"id": self.id, "module": self.module, "state": self.state, "result": self.result,
             "views": sorted(self.views) or self.timings.get("angles", []), "mode": self.mode,
             "expected_views": self.expected_views}
        if self.error:
            d["error"] = self.error
        if self.timings.get("service"):
            d["timings_s"] = self.timings["service"]
        if self.mode == "streaming":   # what the result came from: "reused", "warm_start" or "none"
            d["speculation"] = {"state": self.spec_state, "views": self.spec_views,
                                "used": self.timings.get("speculation_used")}
        return d


#: A job's modes (see :class:`Service`).
MODES = ("streaming", "exact")

#: Hook name the pipeline may offer: ``localize(reference, points, merged=MergeResult, ...)``
#: takes views already preprocessed and merged (see docs/service.md, "What streams").
_MERGED_HOOK = "merged"


def run_localization(reference, points, views: list, calibration, config, table_angle_deg: float,
                     merger=None, fixture=None, warm_start=None, merged=None, on_stage=None):
    """The part of a job that runs after its last view: merge (or finish the streaming merge),
    register, check. One function, so the streaming hook can be swapped in here alone.

    Parameters
    ----------
    reference : Cloud
    points : SupportPoints
    views : list of (float, Cloud)
        The job's captures in arrival order (camera frame, mm; angle in degrees).
    calibration : Calibration
    config : PipelineConfig
    table_angle_deg : float
    merger : batloc.acquisition.Merger or None
        Views already preprocessed as they arrived; used only when :func:`batloc.localize`
        takes a merged result (``merged=``), else the views are processed here.
    fixture : (vertices (V, 3), triangles (F, 3)) or None
        The module type's fixture mesh (object frame, mm), passed where :func:`batloc.localize`
        takes ``fixture=``.
    warm_start : LocalizationResult or None
        A speculative result on all views but the last (streaming mode), passed where
        :func:`batloc.localize` takes ``warm_start=``.
    merged : MergeResult or None
        Views merged already (the speculation's views so far); replaces ``merger``.
    on_stage : callable or None
        :func:`batloc.localize`'s progress hook (the speculation gives up in it).

    Returns
    -------
    LocalizationResult
    """
    from ..pipeline import localize

    takes = inspect.signature(localize).parameters
    kw = {"calibration": calibration, "config": config, "table_angle_deg": table_angle_deg}
    if fixture is not None and "fixture" in takes:
        kw["fixture"] = fixture
    if warm_start is not None and "warm_start" in takes:
        kw["warm_start"] = warm_start
    if on_stage is not None and "on_stage" in takes:
        kw["on_stage"] = on_stage
    if merged is not None and _MERGED_HOOK in takes:
        return localize(reference, points, merged=merged, **kw)
    if merger is not None and _MERGED_HOOK in takes:
        return localize(reference, points, merged=merger.finish(), **kw)
    return localize(reference, points, views=views, **kw)


def streaming_available() -> bool:
    """Whether :func:`batloc.localize` takes views merged as they arrived (``merged=``)."""
    from ..pipeline import localize

    return _MERGED_HOOK in inspect.signature(localize).parameters


def scene_json(scene: dict) -> dict:
    """A job's scene (see :meth:`Service._scene`) as JSON-ready lists, coordinates to 0.01 mm."""
    return {**scene, "scan": np.round(scene["scan"].astype(np.float64), 2).tolist(),
            "model": np.round(scene["model"].astype(np.float64), 2).tolist()}


def _subsample(P: np.ndarray, n: int) -> np.ndarray:
    P = np.asarray(P, float)
    return P[:: max(1, int(np.ceil(len(P) / n)))] if len(P) else P


class Service:
    """The cell service without its network layers.

    Parameters
    ----------
    state_dir : Path
        Module types and the reference cache live here.
    limits : ServiceLimits
    default_preset : str
    localize_fn : callable, optional
        Replaces :func:`run_localization` (tests inject failures with it).
    clock : callable
        Seconds; ``time.monotonic`` by default (tests move it to expire jobs).
    default_mode : {"streaming", "exact"}
        A job's mode unless it names one: ``streaming`` runs the pipeline on all views but the
        last while the table turns, and refines that when the last view lands; ``exact`` runs
        it on all views after the last (the result equals ``batloc localize``).
    """

    def __init__(self, state_dir: str | Path, limits: ServiceLimits = ServiceLimits(), default_preset: str = "B",
                 localize_fn: Callable | None = None, clock: Callable[[], float] = time.monotonic,
                 default_mode: str = "exact"):
        from ..config import get_preset

        self.limits = limits
        self.default_config = get_preset(default_preset)
        self.modules = ModuleStore(Path(state_dir), self.default_config)
        self._localize = localize_fn or run_localization
        self._speculate_fn = run_localization
        self._clock = clock
        if default_mode not in MODES:
            raise ValueError(f"default_mode must be one of {MODES}, not {default_mode!r}")
        self.default_mode = default_mode
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._lock = threading.RLock()
        self._queue: list[Job] = []
        self._spec_queue: list[Job] = []   # speculations wait behind every finished job
        self._cv = threading.Condition(self._lock)
        self._stop = False
        self._worker = threading.Thread(target=self._work, name="batloc-worker", daemon=True)
        self._worker.start()
        self.started = time.time()
        self.warm_up_s: float | None = None
        self.last: Job | None = None

    # ---- life cycle
    def warm_up(self) -> float:
        """Compile / load the pipeline's kernels once (seconds)."""
        from ..pipeline import warm_up

        self.warm_up_s = warm_up()
        return self.warm_up_s

    def close(self, timeout_s: float = 10.0) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._worker.join(timeout_s)

    # ---- jobs
    def start_job(self, module: str, calibration: dict | None = None, preset: str | None = None,
                  table_angle_deg: float = 0.0, mode: str | None = None, views: int | None = None) -> Job:
        """Open a job for a prepared module type. ``calibration`` is the calibration JSON object;
        ``mode`` ``streaming`` or ``exact`` (default: the service's); ``views`` how many views the
        cell will send (default 8, one every 45 degrees): in streaming mode the pipeline runs on
        the views so far once all but one are in."""
        from .. import io
        from ..config import get_preset

        self.expire()
        mt = self.modules.get(module)
        try:
            cfg = mt.config(get_preset(preset) if preset else self.default_config)
        except InputError as e:
            raise BadRequest(_sentence(e)) from None
        if not isinstance(calibration, dict):
            raise BadRequest("the job needs a calibration object with object_to_camera (and camera_to_robot "
                             "for robot coordinates)")
        calib = _read_upload(json.dumps(calibration).encode(), ".json", io.read_calibration, "calibration",
                             self.modules.tmp_dir)
        if calib.object_to_camera is None:
            raise Unprocessable("calibration: merging views needs object_to_camera (run `batloc calibrate turntable`)")
        try:
            angle = float(table_angle_deg)
        except (TypeError, ValueError):
            raise BadRequest(f"table_angle_deg must be a number, not {table_angle_deg!r}") from None
        if not np.isfinite(angle):
            raise BadRequest("table_angle_deg must be finite")
        mode = self.default_mode if mode in (None, "") else mode
        if mode not in MODES:
            raise BadRequest(f"mode must be 'streaming' or 'exact', not {mode!r}")
        n_views = 8 if views is None else views
        whole = isinstance(n_views, int) and not isinstance(n_views, bool)
        if not whole or not 1 <= n_views <= self.limits.max_views_per_job:
            raise BadRequest(f"views must be a whole number of views from 1 to {self.limits.max_views_per_job}, "
                             f"not {views!r}")
        self.modules.reference(module, cfg)   # built before the first view, not after the last
        now = self._clock()
        with self._lock:
            n_open = sum(j.state == "open" for j in self._jobs.values())
            if n_open >= self.limits.max_open_jobs:
                raise Busy(f"{n_open} jobs are open already; finish or let them expire first")
            job = Job(uuid.uuid4().hex[:16], module, cfg, calib, angle, time.time(), now + self.limits.job_ttl_s,
                      mode=mode, expected_views=n_views)
            self._jobs[job.id] = job
            self._trim()
        return job

    def job(self, job_id: str) -> Job:
        self.expire()
        with self._lock:
            j = self._jobs.get(job_id)
        if j is None:
            raise NotFound(f"no job with id {job_id!r} (finished jobs are kept for the last {self.limits.history})")
        return j

    def jobs(self) -> list[Job]:
        """Newest first."""
        self.expire()
        with self._lock:
            return list(reversed(self._jobs.values()))

    def open_job(self, job_id: str) -> Job:
        """The job, which must be open (taking views): else 404, 409 or 410."""
        j = self.job(job_id)
        if j.state != "open":
            if j.error_kind == "expired":
                raise Gone(f"job {job_id} expired: {j.error}")
            raise Conflict(f"job {job_id} is {j.state}; views go to an open job")
        return j

    def add_view(self, job_id: str, angle_deg: float, data: bytes, filename: str = "view.ply") -> dict:
        """Read and check one capture (camera frame at ``angle_deg``) and keep it in the job."""
        from .. import io

        j = self.open_job(job_id)
        try:
            angle = float(angle_deg)
        except (TypeError, ValueError):
            raise BadRequest(f"table angle {angle_deg!r} is not a number") from None
        if not np.isfinite(angle):
            raise BadRequest("the table angle must be finite")
        ext = Path(filename).suffix.lower() or ".ply"
        if ext not in VIEW_EXTS:
            raise BadRequest(f"a view is a .ply, .pcd or .xyz capture, not {ext!r}")
        if not data:
            raise BadRequest("the view is empty: send one capture as a binary PLY")
        if len(data) > self.limits.max_view_bytes:
            raise TooLarge(f"the view has {len(data)} bytes, more than the {self.limits.max_view_bytes} allowed")
        key = round(angle % 360.0, 6)
        with self._lock:
            if key in j.views or key in j.pending:
                raise Conflict(f"job {job_id} already has a view at table angle {angle:g} deg")
            if len(j.views) + len(j.pending) >= self.limits.max_views_per_job:
                raise Conflict(f"job {job_id} already has {len(j.views)} views, the most allowed")
            j.pending.add(key)  # a second upload at this angle is refused while this one is read
        try:
            what = f"view at table angle {angle:g} deg"
            t0 = time.perf_counter()
            cloud = _read_upload(data, ext, io.read_cloud, what, self.modules.tmp_dir)
            if streaming_available():  # preprocess now, while the table turns to the next angle
                self._stream(j, cloud, angle, what)
            dt = time.perf_counter() - t0
        finally:
            with self._lock:
                j.pending.discard(key)
        with self._lock:
            if j.state != "open":
                raise Conflict(f"job {job_id} is {j.state}; views go to an open job")
            j.views[key] = cloud
            j.view_seconds[key] = dt
            j.expires_at = self._clock() + self.limits.job_ttl_s
            if (j.mode == "streaming" and j.spec_state is None and j.merger is not None
                    and 1 < j.expected_views == len(j.views) + 1):
                j.spec_state = "queued"   # all views but the last: localize them while the table turns
                self._spec_queue.append(j)
                self._cv.notify()
        return {"id": j.id, "angle_deg": key, "points": int(len(cloud)), "views": len(j.views)}

    def _stream(self, j: Job, cloud, angle: float, what: str) -> None:
        """Feed the job's :class:`~batloc.acquisition.Merger` (one view at a time per job)."""
        from ..acquisition import Merger

        with j.lock:
            if j.merger is None:
                j.merger = Merger(j.calibration.object_to_camera, config=j.config.preprocess)
            try:
                j.merger.add_view(cloud, angle)   # unchanged when the view is refused
            except InputError as e:
                raise Unprocessable(f"{what}: {_sentence(e)}") from None

    def finish(self, job_id: str) -> Future:
        """Queue the job for the worker; the future resolves to the job when it is done or failed."""
        with self._lock:
            j = self.open_job(job_id)
            if not j.views:
                raise Conflict(f"job {job_id} has no views yet; PUT at least one before finishing")
            if len(self._queue) >= self.limits.max_queued:
                raise Busy(f"{len(self._queue)} jobs are waiting for the worker already; try again shortly")
            j.state = "running"
            j.t_finish = time.perf_counter()
            j.future = Future()
            j.future.set_running_or_notify_cancel()  # a waiter that goes away cannot cancel it
            self._queue.append(j)
            self._cv.notify()
        return j.future

    def run(self, job_id: str, timeout_s: float | None = None) -> Job:
        """Finish and wait (for callers without an event loop)."""
        return self.finish(job_id).result(timeout_s)

    # ---- the worker
    def _work(self):
        while True:
            with self._cv:
                while not self._queue and not self._spec_queue and not self._stop:
                    self._cv.wait(1.0)
                if self._stop:
                    for j in self._queue:
                        self._fail(j, "the service stopped before this job ran", "internal")
                    return
                if self._queue:   # a finished job never waits for another job's speculation to start
                    j, speculate = self._queue.pop(0), False
                else:
                    j, speculate = self._spec_queue.pop(0), True
            if speculate:
                self._speculate(j)
            else:
                self._run_one(j)

    def _speculate(self, j: Job):
        """Localize the views so far (all but the last) while the table turns to the last one;
        :meth:`_run_one` refines this when the job is finished. A failure only drops the
        speculation (the job then runs in full)."""
        with self._lock:
            if j.state not in ("open", "running") or j.merger is None:
                j.spec_state = "dropped"
                return
            j.spec_state = "running"
        t0 = time.perf_counter()
        try:
            ref = self.modules.reference(j.module, j.config)
            m = self.modules.get(j.module)
            with j.lock:  # the merge of the views so far; a view arriving meanwhile waits for this copy
                merged = j.merger.so_far()

            def on_stage(stage: str):
                # the last view came before the deform stage started: the full run costs at most one
                # more coarse registration than refining this would, so this one gives up
                if stage in ("coarse_registration", "fine_registration") and \
                        (len(j.views) + len(j.pending) > merged.n_views or j.state != "open"):
                    raise _Abandoned(stage)

            res = self._speculate_fn(ref, m.points, [], j.calibration, j.config, j.table_angle_deg,
                                     fixture=m.fixture, merged=merged, on_stage=on_stage)
            if res.extras and "rigid_fitness" in res.extras:
                from ..pipeline import warm_fitness

                warm_fitness(res)  # computed now, while the table turns, not in the job's latency
        except _Abandoned:
            log.info("job %s: speculation on %d views abandoned (the last view came first)", j.id, merged.n_views)
            with self._lock:
                j.spec_state = "abandoned"
            return
        except Exception as e:  # noqa: BLE001 (the full run at finish reports whatever is wrong)
            log.info("job %s: speculation on %d views dropped: %s", j.id, len(j.views), _sentence(e))
            with self._lock:
                j.spec_state = "failed"
            return
        with self._lock:
            j.spec, j.spec_views, j.spec_state = res, int(merged.n_views), "done"
            j.timings["speculation_s"] = time.perf_counter() - t0

    def _run_one(self, j: Job):
        t_start = time.perf_counter()
        try:
            ref = self.modules.reference(j.module, j.config)
            m = self.modules.get(j.module)
            views = [(a, j.views[a]) for a in j.views]  # arrival order
            with j.lock:  # a view still being preprocessed lands first
                n_merged = None if j.merger is None else j.merger.n_views
                spec = j.spec if j.mode == "streaming" and j.spec_state == "done" else None
                if spec is not None and n_merged == j.spec_views:
                    res, used = spec, "reused"   # no view came after it: it ran on exactly these views
                else:
                    kw = {} if spec is None or n_merged != j.spec_views + 1 else {"warm_start": spec}
                    used = "warm_start" if kw else "none"
                    res = self._localize(ref, m.points, views, j.calibration, j.config, j.table_angle_deg,
                                         merger=j.merger, fixture=m.fixture, **kw)
            j.timings["speculation_used"] = used
            d = res.to_dict()
            scene = self._scene(res, d)
        except ServiceError as e:
            self._fail(j, e.message, "input")
            return
        except InputError as e:
            self._fail(j, _sentence(e), "input")
            return
        except Exception as e:  # a crash of this job's computation never takes the service down
            log.exception("job %s failed", j.id)
            self._fail(j, f"internal error in the job's worker: {type(e).__name__}: {_sentence(e)}", "internal")
            return
        self._end(j, t_start, result=d, scene=scene)

    def _release(self, j: Job, t_start: float, t_end: float):
        j.timings["service"] = {"read_views": float(sum(j.view_seconds.values())),
                                "queued": float(t_start - j.t_finish) if j.t_finish else 0.0,
                                "finish_to_result": float(t_end - j.t_finish) if j.t_finish else 0.0}
        if j.mode == "streaming" and "speculation_s" in j.timings:
            j.timings["service"]["speculation"] = float(j.timings["speculation_s"])
        j.timings["angles"] = sorted(j.views)
        j.views = {}   # the captures are no longer needed
        j.merger = None
        j.spec = None

    def _end(self, j: Job, t_start: float | None = None, *, result: dict | None = None, scene: dict | None = None,
             error: str | None = None, kind: str | None = None):
        """The job is done (``result``) or failed (``error`` of ``kind``); wake whoever waits on it."""
        now = time.perf_counter()
        with self._lock:
            j.result, j.scene, j.error, j.error_kind = result, scene, error, kind
            j.state = "done" if error is None else "failed"
            self._release(j, now if t_start is None else t_start, now)
            self.last = j
        if j.future is not None and not j.future.done():
            j.future.set_result(j)

    def _fail(self, j: Job, message: str, kind: str = "input"):
        self._end(j, error=message, kind=kind)

    def _scene(self, res, d: dict) -> dict:
        """A light copy of the result's clouds for the operator page (camera frame, mm).

        Support points come from the result JSON (``camera`` coordinates; a rejected result has
        none, so the page then shows the scan alone)."""
        n = self.limits.scene_points
        ex = res.extras
        scan = ex.get("scan")
        model = ex.get("model_deformed")
        pts = []
        for p in d.get("points", []):
            if p.get("camera") is not None:
                pts.append({"id": p["id"], "xyz": np.round(np.asarray(p["camera"], float), 3).tolist(),
                            "status": p.get("status") or ("ok" if d.get("status") == "ok" else "uncertain"),
                            "sigma_mm": p.get("sigma_mm")})
        empty = np.zeros((0, 3), np.float32)
        return {"status": d.get("status"),   # clouds kept compact (float32); JSON only when asked for
                "scan": _subsample(scan.points, n).astype(np.float32) if scan is not None else empty,
                "model": _subsample(model, n).astype(np.float32) if model is not None else empty,
                "points": pts}

    # ---- expiry and history
    def expire(self) -> int:
        """Fail open jobs whose last view is older than the TTL; returns how many expired."""
        now = self._clock()
        n = 0
        with self._lock:
            for j in self._jobs.values():
                if j.state == "open" and now > j.expires_at:
                    j.error = f"expired: no view and no finish for {self.limits.job_ttl_s:g} s"
                    j.error_kind = "expired"
                    j.state = "failed"
                    j.timings["angles"] = sorted(j.views)
                    j.views = {}
                    j.merger = None
                    j.spec = None
                    n += 1
            self._trim()
        return n

    def _trim(self):
        ended = [k for k, j in self._jobs.items() if j.state in ("done", "failed")]
        for k in ended[: max(0, len(ended) - self.limits.history)]:
            del self._jobs[k]

    def status(self) -> dict:
        with self._lock:
            return {"modules": self.modules.names(), "jobs": len(self._jobs), "queued": len(self._queue),
                    "warm_up_s": self.warm_up_s, "streaming": streaming_available(), "mode": self.default_mode,
                    "uptime_s": time.time() - self.started}


def token_matches(given: str | None, expected: str | None) -> bool:
    """Constant-time comparison of a bearer token (None expected: no token needed)."""
    import hmac

    if expected is None:
        return True
    if given is None:
        return False
    return hmac.compare_digest(hashlib.sha256(given.encode()).digest(), hashlib.sha256(expected.encode()).digest())
