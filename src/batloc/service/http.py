"""The cell service's HTTP/JSON layer (FastAPI): a thin shell over :class:`~batloc.service.core.Service`.

Routes (``../shared/SPEC.md``, "The cell service"; docs/service.md has the full table):

- ``PUT /v1/modules/{name}`` multipart ``reference``, ``points``, optional ``fixture`` and text field
  ``reference_up`` ("x,y,z", as ``--reference-up``) -> 201 summary
- ``POST /v1/jobs`` ``{"module", "calibration", "preset", "table_angle_deg"}`` and optionally ``"mode"``
  (``streaming``/``exact``) and ``"views"`` (how many the cell sends, default 8) -> 201 ``{"id"}``
- ``PUT /v1/jobs/{id}/views/{angle_deg}`` body: one capture (binary PLY) -> 202
- ``POST /v1/jobs/{id}/finish`` -> 200 the result JSON (any status)
- ``GET /v1/jobs/{id}`` -> ``{"state", "result", ...}``; ``GET /v1/jobs`` the latest jobs;
  ``GET /v1/jobs/{id}/scene`` the clouds for the operator page; ``GET /`` the operator page.

Every refusal is 4xx ``{"error": "one sentence"}``; a job whose computation crashed answers 500
``{"error": ...}`` without a traceback, and the service keeps serving. With a token every route
needs ``Authorization: Bearer <token>`` (the operator page: open ``/?token=...`` once; it sets
a cookie).
"""

import asyncio
import logging
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

from .core import BadRequest, Conflict, Service, ServiceError, TooLarge, scene_json, token_matches

log = logging.getLogger(__name__)

__all__ = ["create_app"]

PAGE_DIR = Path(__file__).parent / "page"
COOKIE = "batloc_token"


def _error(status: int, message: str, **extra):
    return JSONResponse({"error": message, **extra}, status_code=status)


async def _read_body(request, limit: int) -> bytes:
    """The request body, refused with 413 once it passes ``limit`` bytes (checked while it streams)."""
    n = request.headers.get("content-length")
    if n is not None and n.isdigit() and int(n) > limit:
        raise TooLarge(f"the body has {n} bytes, more than the {limit} allowed")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise TooLarge(f"the body is larger than the {limit} bytes allowed")
        chunks.append(chunk)
    return b"".join(chunks)


def create_app(service: Service, token: str | None = None):
    """The FastAPI application over ``service``; ``token`` (if any) is required on every route."""

    app = FastAPI(title="batloc cell service", version="1", docs_url=None, redoc_url=None, openapi_url=None)
    app.state.service = service

    @app.middleware("http")
    async def guard(request: Request, call_next):
        if token is not None:
            auth = request.headers.get("authorization", "")
            given = auth[7:].strip() if auth[:7].lower() == "bearer " else request.cookies.get(COOKIE)
            from_query = request.url.path == "/" and request.query_params.get("token")
            if not token_matches(given, token) and not (from_query and token_matches(from_query, token)):
                return _error(401, "this service needs 'Authorization: Bearer <token>' (the token in --token-file)")
            if from_query:
                resp = RedirectResponse("/", status_code=303)
                resp.set_cookie(COOKIE, from_query, httponly=True, samesite="strict")
                return resp
        try:
            return await call_next(request)
        except Exception as e:  # never a traceback to the client
            log.exception("unhandled error on %s %s", request.method, request.url.path)
            return _error(500, f"internal error: {type(e).__name__}; the service is still running")

    @app.exception_handler(ServiceError)
    async def _service_error(_, e: ServiceError):
        return _error(e.status, e.message)

    @app.exception_handler(RequestValidationError)
    async def _validation(_, e: RequestValidationError):
        errs = e.errors()
        first = errs[0] if errs else {}
        where = ".".join(str(x) for x in first.get("loc", ()) if x != "body") or "request"
        return _error(422, f"{where}: {first.get('msg', 'invalid request')}")

    @app.exception_handler(StarletteHTTPException)
    async def _http(_, e: StarletteHTTPException):
        msg = e.detail if isinstance(e.detail, str) else "request refused"
        return _error(e.status_code, msg)

    # ---- module types
    @app.put("/v1/modules/{name}", status_code=201)
    async def prepare_module(name: str, request: Request):
        lim = service.limits.max_module_bytes
        n = request.headers.get("content-length")
        if n is not None and n.isdigit() and int(n) > lim:
            raise TooLarge(f"the upload has {n} bytes, more than the {lim} allowed")
        try:
            form = await request.form(max_files=3, max_fields=8, max_part_size=lim)
        except Exception as e:  # a malformed multipart body
            raise BadRequest(f"expected a multipart form with 'reference' and 'points' files: {e}") from None
        parts = {}
        for key in ("reference", "points", "fixture"):
            f = form.get(key)
            if f is None or isinstance(f, str):
                if key != "fixture" and f is None:
                    raise BadRequest(f"the multipart form lacks the '{key}' file")
                if isinstance(f, str):
                    raise BadRequest(f"'{key}' must be a file part, not a text field")
                continue
            parts[key] = (await f.read(), f.filename or "")
        up = form.get("reference_up")
        if up is not None and not isinstance(up, str):
            raise BadRequest("'reference_up' must be a text field \"x,y,z\"")
        await form.close()
        ref, ref_name = parts["reference"]
        pts, _ = parts["points"]
        fx, fx_name = parts.get("fixture", (None, None))
        summary = await asyncio.to_thread(service.modules.prepare, name, ref, ref_name, pts, fx, fx_name, up)
        return summary

    @app.get("/v1/modules")
    async def list_modules():
        return {"modules": service.modules.names()}

    @app.get("/v1/modules/{name}")
    async def get_module(name: str):
        return service.modules.get(name).summary(service.default_config)

    # ---- jobs
    @app.post("/v1/jobs", status_code=201)
    async def start_job(request: Request):
        import json

        body = await _read_body(request, 1 << 20)
        try:
            d = json.loads(body or b"null")
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise BadRequest("the body must be JSON: {\"module\": name, \"calibration\": {...}}") from None
        if not isinstance(d, dict) or not isinstance(d.get("module"), str):
            raise BadRequest("the body must be a JSON object naming the module type: {\"module\": name, ...}")
        unknown = set(d) - {"module", "calibration", "preset", "table_angle_deg", "mode", "views"}
        if unknown:
            raise BadRequest(f"unknown field(s) {', '.join(sorted(unknown))}")
        job = await asyncio.to_thread(service.start_job, d["module"], d.get("calibration"), d.get("preset"),
                                      d.get("table_angle_deg", 0.0), d.get("mode"), d.get("views"))
        return {"id": job.id, "module": job.module, "state": job.state, "expires_in_s": service.limits.job_ttl_s,
                "mode": job.mode, "views": job.expected_views}

    @app.put("/v1/jobs/{job_id}/views/{angle}", status_code=202)
    async def add_view(job_id: str, angle: str, request: Request, format: str = "ply"):
        service.open_job(job_id)  # 404/409/410 before the body is read
        data = await _read_body(request, service.limits.max_view_bytes)
        return await asyncio.to_thread(service.add_view, job_id, angle, data, f"view.{format.lower()}")

    @app.post("/v1/jobs/{job_id}/finish")
    async def finish(job_id: str):
        fut = service.finish(job_id)
        # shielded: a client that disconnects does not cancel the job; its result stays under GET
        job = await asyncio.shield(asyncio.wrap_future(fut))
        if job.state == "done":
            # the result is plain JSON types already: rendered directly (FastAPI's jsonable_encoder
            # walk of a 270 kB result took 38 ms of the job's latency)
            return JSONResponse(job.result)
        status = 500 if job.error_kind == "internal" else 422
        return _error(status, job.error or "the job failed", state=job.state, id=job.id)

    @app.get("/v1/jobs")
    async def list_jobs(limit: int = 20):
        return {"jobs": [j.summary() for j in service.jobs()[: max(1, min(limit, 200))]],
                "service": service.status()}

    @app.get("/v1/jobs/{job_id}")
    async def get_job(job_id: str):
        return service.job(job_id).public()

    @app.get("/v1/jobs/{job_id}/scene")
    async def get_scene(job_id: str):
        j = service.job(job_id)
        if j.scene is None:
            raise Conflict(f"job {job_id} has no scene to show ({j.state})")
        return JSONResponse(scene_json(j.scene))

    @app.get("/v1/status")
    async def status():
        return service.status()

    # ---- the operator page
    @app.get("/")
    async def page():
        return FileResponse(PAGE_DIR / "index.html", media_type="text/html")

    app.mount("/static", StaticFiles(directory=PAGE_DIR), name="static")
    return app
