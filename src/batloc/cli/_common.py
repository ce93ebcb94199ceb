"""Small helpers shared by the command modules."""
from __future__ import annotations

import sys

from rich.console import Console


def console(quiet: bool = False) -> Console:
    """A Rich console on stderr, silent under ``--quiet`` or when stderr is not a terminal."""
    return Console(stderr=True, quiet=quiet or not sys.stderr.isatty())


def stdout_console() -> Console:
    return Console()
