"""Running the service: uvicorn (HTTP) and, optionally, the OPC UA server in one event loop.

:func:`serve` is what ``batloc serve`` runs (until interrupted); :class:`ServiceThread` runs the
same in a background thread on ephemeral ports (tests, benchmarks, embedding in a cell's own
Python program).
"""
from __future__ import annotations

import asyncio
import logging
import socket
import threading
from dataclasses import dataclass

from .core import Service

log = logging.getLogger(__name__)

__all__ = ["serve", "ServiceThread", "Endpoints"]


@dataclass(frozen=True)
class Endpoints:
    """Where a running service listens."""

    http_url: str
    opcua_url: str | None


def _bind(host: str, port: int) -> socket.socket:
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    s = socket.socket(fam, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((host, port))
    s.listen(128)
    s.setblocking(False)
    return s


def _free_port(host: str) -> int:
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


async def _run(service: Service, sock: socket.socket, token: str | None, opcua_port: int | None, host: str,
               started: threading.Event | None, box: dict, opcua_user: tuple[str, str] | None,
               opcua_cert: tuple[str, str] | None = None):
    import uvicorn

    from .http import create_app

    app = create_app(service, token)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off"))
    box["server"] = server
    ua = None
    if opcua_port is not None:
        from .opcua import start_opcua

        ua = await start_opcua(service, host, opcua_port, user=opcua_user, certificate=opcua_cert)
        box["opcua_url"] = ua.endpoint_url
    box["loop"] = asyncio.get_running_loop()

    async def sweep():  # open jobs never finished expire even when nobody asks
        while not server.should_exit:
            service.expire()
            await asyncio.sleep(1.0)

    sweeper = asyncio.create_task(sweep())
    if started is not None:
        async def announce():
            while not server.started:
                await asyncio.sleep(0.02)
            started.set()
        asyncio.create_task(announce())
    try:
        await server.serve(sockets=[sock])
    finally:
        sweeper.cancel()
        if ua is not None:
            await ua.stop()


def serve(service: Service, host: str = "127.0.0.1", port: int = 8470, opcua_port: int | None = 4840,
          token: str | None = None, opcua_user: tuple[str, str] | None = None,
          opcua_cert: tuple[str, str] | None = None, on_ready=None) -> None:
    """Serve until interrupted (``batloc serve``). ``on_ready(Endpoints)`` is called once listening."""
    sock = _bind(host, port)
    box: dict = {}
    started = threading.Event()

    def ready():
        started.wait()
        if on_ready is not None:
            on_ready(Endpoints(f"http://{host}:{sock.getsockname()[1]}", box.get("opcua_url")))

    threading.Thread(target=ready, daemon=True).start()
    try:
        asyncio.run(_run(service, sock, token, opcua_port, host, started, box, opcua_user, opcua_cert))
    finally:
        sock.close()
        service.close()


class ServiceThread:
    """The service on 127.0.0.1 in a background thread, on ephemeral ports.

    >>> with ServiceThread(Service(tmp)) as st:     # doctest: +SKIP
    ...     httpx.get(st.endpoints.http_url + "/v1/status")
    """

    def __init__(self, service: Service, *, host: str = "127.0.0.1", token: str | None = None,
                 opcua: bool = False, opcua_user: tuple[str, str] | None = None,
                 opcua_cert: tuple[str, str] | None = None, start_timeout_s: float = 30.0):
        self.service = service
        self._sock = _bind(host, 0)
        self._box: dict = {}
        self._started = threading.Event()
        opcua_port = _free_port(host) if opcua else None

        def target():
            try:
                asyncio.run(_run(service, self._sock, token, opcua_port, host, self._started, self._box, opcua_user,
                                 opcua_cert))
            except BaseException as e:  # noqa: BLE001 - handed to the starting thread
                self._box["error"] = e
                self._started.set()

        self._thread = threading.Thread(target=target, name="batloc-service", daemon=True)
        self._thread.start()
        if not self._started.wait(start_timeout_s):
            raise RuntimeError(f"the service did not start within {start_timeout_s} s")
        if "error" in self._box:
            self._sock.close()
            raise RuntimeError(f"the service failed to start: {self._box['error']}") from self._box["error"]
        self.endpoints = Endpoints(f"http://{host}:{self._sock.getsockname()[1]}", self._box.get("opcua_url"))

    def stop(self, timeout_s: float = 10.0) -> None:
        server = self._box.get("server")
        if server is not None:
            server.should_exit = True
        self._thread.join(timeout_s)
        self._sock.close()
        self.service.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()
