"""``batloc serve``: the cell service (HTTP on --port, OPC UA on --opcua-port), until interrupted."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

LOOPBACK = ("127.0.0.1", "::1", "localhost")


def register(app: typer.Typer) -> None:
    @app.command("serve")
    def serve_cmd(
        host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on (default: this host only)."),
        port: int = typer.Option(8470, "--port", min=0, max=65535, help="HTTP port."),
        opcua_port: int = typer.Option(4840, "--opcua-port", min=0, max=65535,
                                       help="OPC UA port (0: no OPC UA server)."),
        token_file: Optional[Path] = typer.Option(None, "--token-file", help="File holding the bearer token every "
                                                  "HTTP request must carry; OPC UA then needs user 'batloc' with "
                                                  "the token as password."),
        opcua_cert: Optional[Path] = typer.Option(None, "--opcua-cert", help="OPC UA server certificate (PEM or "
                                                  "DER): the endpoint then takes only signed and encrypted "
                                                  "connections (Basic256Sha256). Needs --opcua-key."),
        opcua_key: Optional[Path] = typer.Option(None, "--opcua-key", help="The OPC UA certificate's private key."),
        state_dir: Optional[Path] = typer.Option(None, "--state-dir", help="Where prepared module types and "
                                                 "their references are kept (default ~/.cache/batloc/service)."),
        preset: str = typer.Option("B", "--preset", help="Default preset of jobs that name none."),
        job_ttl: float = typer.Option(600.0, "--job-ttl", min=1.0, help="Seconds an open job waits for its "
                                      "next view or finish before it expires."),
        streaming: bool = typer.Option(False, "--streaming", help="Jobs that name no mode stream: a speculative "
                                       "run on all views but the last while the table turns, refined when it "
                                       "lands (up to ~0.9 mm from `batloc localize`'s result; docs/service.md). "
                                       "Default: exact, equal to `batloc localize` on the same views."),
    ):
        """Serve localization jobs to a cell: kernels compiled and module types prepared once, views taken as
        the table turns, the result as soon as the last view is in (docs/service.md)."""
        import logging

        from ..errors import InputError
        from ..service import Service, ServiceLimits
        from ..service.run import serve
        from ._common import stdout_console

        token = None
        if token_file is not None:
            try:
                token = token_file.read_text().strip()
            except OSError as e:
                raise InputError(token_file, f"cannot read the token file: {e.strerror}") from None
            if len(token) < 16:
                raise InputError(token_file, "the token must have at least 16 characters")
        try:
            import fastapi  # noqa: F401
            import uvicorn  # noqa: F401
            if opcua_port:
                import asyncua  # noqa: F401
        except ModuleNotFoundError as e:
            raise InputError(None, f"`batloc serve` needs the [serve] extra ({e.name} is missing): "
                             "pip install 'batloc[serve]'") from None
        if (opcua_cert is None) != (opcua_key is None):
            raise InputError(opcua_cert or opcua_key, "give both --opcua-cert and --opcua-key")
        for f in (opcua_cert, opcua_key):
            if f is not None and not f.is_file():
                raise InputError(f, "no such file")
        cert = (str(opcua_cert), str(opcua_key)) if opcua_cert is not None else None
        log = logging.getLogger("batloc.serve")
        if host not in LOOPBACK and token is None:
            log.warning("listening on %s without --token-file: anyone on the network may use this service", host)
        so = stdout_console()
        state = state_dir or Path.home() / ".cache" / "batloc" / "service"
        svc = Service(state, ServiceLimits(job_ttl_s=job_ttl), default_preset=preset,
                      default_mode="streaming" if streaming else "exact")
        so.print("compiling / loading kernels ...")
        t = svc.warm_up()
        so.print(f"kernels ready in {t:.1f} s")
        loaded = svc.modules.load_saved()
        if loaded:
            so.print(f"module types prepared again from {state}: {', '.join(loaded)}")

        def ready(ep):
            so.print(f"serving on {ep.http_url}" + (f" and {ep.opcua_url}" if ep.opcua_url else "")
                     + (" (bearer token required)" if token else ""))

        try:
            serve(svc, host, port, opcua_port or None, token, ("batloc", token) if token else None, cert,
                  on_ready=ready)
        except OSError as e:
            raise InputError(None, f"cannot listen on {host} (HTTP port {port}, OPC UA port {opcua_port}): "
                             f"{e.strerror or e}") from None
