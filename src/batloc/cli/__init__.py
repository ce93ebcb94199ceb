"""The ``batloc`` command line (Typer). Thin: each command lives in its own module and
imports the library lazily, inside the command, so ``batloc --help`` is instant.

Exit codes (``../shared/SPEC.md``): 0 ok, 2 bad input or usage, 3 rejected, 1 anything else.
"""
from __future__ import annotations

import importlib
import logging
import sys

import typer

from .. import __version__

app = typer.Typer(
    name="batloc",
    help="Locate planned support points on a deformed battery module, for a disassembly robot.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

#: Command modules; each defines ``register(app)``.
_COMMAND_MODULES = ("demo", "simulate", "reference", "merge", "calibrate", "localize", "bcpd", "serve", "acquire",
                    "campaign")


def _version(value: bool):
    if value:
        typer.echo(f"batloc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
    verbose: bool = typer.Option(False, "--verbose", "-v", help="Log debug messages."),
):
    level = logging.DEBUG if verbose else logging.WARNING
    logging.basicConfig(level=level, format="batloc: %(levelname)s: %(message)s", stream=sys.stderr)


for _name in _COMMAND_MODULES:
    try:
        _mod = importlib.import_module(f"{__name__}._{_name}")
    except ModuleNotFoundError as _e:  # a command module not written yet
        if _e.name != f"{__name__}._{_name}":
            raise
        continue
    _mod.register(app)


def main(argv: list[str] | None = None) -> int:
    """Console entry point: runs the app and maps batloc's errors to the contract's exit codes."""
    import os
    import warnings

    from ..errors import BatlocError

    # numba probes TBB first and warns when the system's is too old; OpenMP is what we want anyway.
    os.environ.setdefault("NUMBA_THREADING_LAYER", "omp")
    warnings.filterwarnings("ignore", message=".*TBB threading layer.*")
    try:
        app(args=argv, standalone_mode=True)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        return code
    except BatlocError as e:
        typer.echo(f"batloc: error: {e}", err=True)
        return e.exit_code
    except KeyboardInterrupt:
        typer.echo("batloc: interrupted", err=True)
        return 130
    except MemoryError:
        typer.echo("batloc: error: out of memory; downsample the input first", err=True)
        return 1
    except Exception as e:  # last resort: one line, never a traceback
        logging.getLogger("batloc").debug("unhandled error", exc_info=True)
        typer.echo(f"batloc: internal error: {type(e).__name__}: {e} (rerun with -v for details)", err=True)
        return 1
    return 0


def entry() -> None:
    sys.exit(main())
