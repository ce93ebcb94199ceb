"""The cell service over OPC UA (asyncua), for PLCs and robot controllers.

One object ``batloc`` under ``Objects`` (namespace ``urn:batloc:service``) with the same
operations as the HTTP API, as methods, and the last finished job as variables. File contents
travel as ``ByteString`` (a client never names a path on the server):

========================  ===================================================================  ==================
method                    inputs                                                               outputs
========================  ===================================================================  ==================
``PrepareModule``         name (String), reference (ByteString), reference_format (String,     summary (String,
                          ``stl``/``obj``/``ply``/``pcd``/``xyz``), points (ByteString, the    JSON)
                          CSV), fixture (ByteString, empty for none), reference_up
                          (String ``x,y,z`` as ``--reference-up``, empty: found)
``StartJob``              module (String), calibration (String, the calibration JSON),         job_id (String)
                          preset (String, empty for B), table_angle_deg (Double)
``AddView``               job_id (String), angle_deg (Double), capture (ByteString, PLY)       points (Int32)
``Finish``                job_id (String)                                                      status (String),
                                                                                               result (String, JSON)
========================  ===================================================================  ==================

Variables (read-only, updated when a job ends): ``LastJobId``, ``LastState`` (done/failed),
``LastStatus`` (ok/partial/rejected, empty when failed), ``LastError``, ``LastResult`` (the result
JSON), ``LastPointIds`` (String[]), ``LastPointStatus`` (String[]), ``LastPointsRobot``
(Double[], x0 y0 z0 x1 ... mm; empty where the result has no robot coordinates),
``LastSigmaMm`` (Double[]).

A refused call answers a Bad status code (``BadInvalidArgument`` for bad input, ``BadNotFound``
for an unknown module or job, ``BadInvalidState`` for a duplicate angle or a job that is not
open, ``BadResourceUnavailable`` when the queue is full, ``BadInternalError`` when a job's worker
crashed) and puts the sentence in ``LastError``.

Security: anonymous and unencrypted on 127.0.0.1 by default. With ``user=(name, password)`` only
that user may connect (``batloc serve --token-file F``: user ``batloc``, the token as password).
With ``certificate=(cert, key)`` (``--opcua-cert``/``--opcua-key``: the server's certificate, PEM
or DER, and its private key) the endpoint offers only ``Basic256Sha256`` with ``SignAndEncrypt``,
so the password and the data travel encrypted: use both when the service is exposed.
"""
from __future__ import annotations

import asyncio
import json
import logging

from .core import Busy, Conflict, Gone, NotFound, Service, ServiceError, token_matches

log = logging.getLogger(__name__)

__all__ = ["start_opcua", "NAMESPACE"]

NAMESPACE = "urn:batloc:service"
_VARS = ("LastJobId", "LastState", "LastStatus", "LastError", "LastResult")
_ARRAYS = {"LastPointIds": "String", "LastPointStatus": "String", "LastPointsRobot": "Double", "LastSigmaMm": "Double"}


def _status_code(e: ServiceError):
    from asyncua import ua

    if isinstance(e, NotFound):
        return ua.StatusCodes.BadNotFound
    if isinstance(e, (Conflict, Gone)):
        return ua.StatusCodes.BadInvalidState
    if isinstance(e, Busy):
        return ua.StatusCodes.BadResourceUnavailable
    return ua.StatusCodes.BadInvalidArgument


class _Refusal(Exception):
    """A refused call: answered with the Bad status ``code`` (asyncua turns any exception raised
    by a method into BadUnexpectedError, so a refusal is returned as a StatusCode instead)."""

    def __init__(self, code):
        super().__init__(code)
        self.code = code


def _refusals(fn):
    """Method wrapper (inside ``uamethod``): a :class:`_Refusal` becomes its status code."""
    import functools

    from asyncua import ua

    @functools.wraps(fn)
    async def wrapper(*args):
        try:
            return await fn(*args)
        except _Refusal as r:
            return ua.StatusCode(r.code)
    return wrapper


class _OneUser:
    """asyncua user manager: one user name and password (constant-time compare)."""

    def __init__(self, name: str, password: str):
        self._name, self._password = name, password

    def get_user(self, iserver, username=None, password=None, certificate=None):
        from asyncua.crypto.permission_rules import User, UserRole

        if username == self._name and token_matches(password, self._password):
            return User(role=UserRole.User)
        return None


async def start_opcua(service: Service, host: str, port: int, *, user: tuple[str, str] | None = None,
                      certificate: tuple[str, str] | None = None):
    """Start the OPC UA server on ``opc.tcp://host:port/batloc/`` (running on the current loop).

    ``user``: (name, password) required of clients; ``certificate``: (certificate file, private
    key file) of the server, which then accepts only signed and encrypted connections.

    Returns the started ``asyncua.Server``; ``await server.stop()`` ends it. Its attribute
    ``endpoint_url`` says where it listens.
    """
    from asyncua import Server, ua
    from asyncua.common.methods import uamethod

    server = Server(user_manager=_OneUser(*user) if user else None)
    await server.init()
    url = f"opc.tcp://{host}:{port}/batloc/"
    server.set_endpoint(url)
    server.set_server_name("batloc cell service")
    if certificate is not None:
        await server.load_certificate(str(certificate[0]))
        await server.load_private_key(str(certificate[1]))
        server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
    else:
        server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    server.set_identity_tokens([ua.UserNameIdentityToken] if user else [ua.AnonymousIdentityToken])
    idx = await server.register_namespace(NAMESPACE)
    obj = await server.nodes.objects.add_object(idx, "batloc")
    nodes = {}
    for name in _VARS:
        nodes[name] = await obj.add_variable(idx, name, "", varianttype=ua.VariantType.String)
    for name, vt in _ARRAYS.items():
        nodes[name] = await obj.add_variable(idx, name, [], varianttype=getattr(ua.VariantType, vt))

    async def set_error(message: str):
        await nodes["LastError"].write_value(message, ua.VariantType.String)

    async def call(fn, *args):
        """Run a core call off the event loop, turning refusals into Bad status codes."""
        try:
            return await asyncio.to_thread(fn, *args)
        except ServiceError as e:
            await set_error(e.message)
            raise _Refusal(_status_code(e)) from None

    def _bytes(b) -> bytes:
        return bytes(b) if b else b""

    @uamethod
    @_refusals
    async def prepare_module(parent, name, reference, reference_format, points, fixture, reference_up):
        fmt = (reference_format or "stl").lower().lstrip(".")
        summary = await call(service.modules.prepare, name, _bytes(reference), f"reference.{fmt}", _bytes(points),
                             _bytes(fixture) or None, "fixture.stl", reference_up or None)
        return json.dumps(summary)

    @uamethod
    @_refusals
    async def start_job(parent, module, calibration, preset, table_angle_deg):
        try:
            calib = json.loads(calibration) if calibration else None
        except json.JSONDecodeError:
            await set_error("calibration must be the calibration JSON object as a string")
            raise _Refusal(ua.StatusCodes.BadInvalidArgument) from None
        job = await call(service.start_job, module, calib, preset or None, float(table_angle_deg or 0.0))
        return job.id

    @uamethod
    @_refusals
    async def add_view(parent, job_id, angle_deg, capture):
        r = await call(service.add_view, job_id, float(angle_deg), _bytes(capture), "view.ply")
        return ua.Variant(int(r["points"]), ua.VariantType.Int32)

    @uamethod
    @_refusals
    async def finish(parent, job_id):
        fut = await call(service.finish, job_id)
        job = await asyncio.shield(asyncio.wrap_future(fut))
        await publish(job)
        if job.state != "done":
            raise _Refusal(ua.StatusCodes.BadInternalError if job.error_kind == "internal"
                           else ua.StatusCodes.BadInvalidArgument)
        return [job.result.get("status", ""), json.dumps(job.result)]

    async def publish(job):
        r = job.result or {}
        pts = r.get("points", [])
        robot = [c for p in pts for c in p.get("robot", [])] if all("robot" in p for p in pts) else []
        vals = {"LastJobId": job.id, "LastState": job.state, "LastStatus": r.get("status", ""),
                "LastError": job.error or "", "LastResult": json.dumps(r) if r else ""}
        for k, v in vals.items():
            await nodes[k].write_value(v, ua.VariantType.String)
        await nodes["LastPointIds"].write_value([p["id"] for p in pts], ua.VariantType.String)
        await nodes["LastPointStatus"].write_value([p.get("status") or r.get("status", "") for p in pts],
                                                   ua.VariantType.String)
        await nodes["LastPointsRobot"].write_value([float(c) for c in robot], ua.VariantType.Double)
        await nodes["LastSigmaMm"].write_value([float(p.get("sigma_mm") or 0.0) for p in pts], ua.VariantType.Double)

    S, B, D = ua.VariantType.String, ua.VariantType.ByteString, ua.VariantType.Double
    await obj.add_method(idx, "PrepareModule", prepare_module, [S, B, S, B, B, S], [S])
    await obj.add_method(idx, "StartJob", start_job, [S, S, S, D], [S])
    await obj.add_method(idx, "AddView", add_view, [S, D, B], [ua.VariantType.Int32])
    await obj.add_method(idx, "Finish", finish, [S], [S, S])
    await server.start()
    server.endpoint_url = url
    log.info("OPC UA on %s", url)
    return server
