"""Small helpers shared by the command modules."""
from __future__ import annotations

from rich.console import Console


def console(quiet: bool = False) -> Console:
    """A Rich console on stderr for progress, silent under ``--quiet``. Without a terminal it prints
    plain lines (Rich adds no colour codes then); ``log_path=False``: no source locations."""
    return Console(stderr=True, quiet=quiet, log_path=False)


def progress_line(con: Console, text: str) -> None:
    """One progress line on ``con``: dim and time-stamped on a terminal, ``batloc: text`` otherwise."""
    if con.quiet:
        return
    if con.is_terminal:
        con.log(f"[dim]{text}[/dim]")
    else:
        con.print(f"batloc: {text}", markup=False, highlight=False, soft_wrap=True)


def stdout_console() -> Console:
    return Console()
