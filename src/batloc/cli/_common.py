"""Small helpers shared by the command modules."""
from __future__ import annotations

from rich.console import Console
from typer.core import TyperCommand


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


class OneLineUsage(TyperCommand):
    """A command whose usage errors (missing or invalid options) are one ``batloc: error:`` line and
    exit 2, like every other bad input, instead of Click's usage box."""

    def parse_args(self, ctx, args):
        try:  # typer >= 0.20 vendors Click
            from typer._click.exceptions import UsageError
        except ImportError:
            from click.exceptions import UsageError
        try:
            return super().parse_args(ctx, args)
        except UsageError as e:
            from ..errors import InputError

            raise InputError(None, f"{e.format_message().rstrip('.')} (see batloc {ctx.info_name} --help)") from None
