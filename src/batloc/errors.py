"""Exceptions that carry the contract's exit codes.

Library code raises these; only the CLI turns them into exit codes and one-line
messages (see ``../shared/SPEC.md``: 2 bad input, 3 rejected, 1 anything else).
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["BatlocError", "InputError", "RejectedError"]


class BatlocError(Exception):
    """Base class of batloc's own errors (exit code 1 unless a subclass says otherwise)."""

    exit_code = 1


class InputError(BatlocError, ValueError):
    """Bad input or usage (exit code 2).

    Parameters
    ----------
    path : str or Path or None
        The file (or folder) at fault; it leads the message so the user knows where to look.
    problem : str
        What is wrong, ideally with how to fix it.
    """

    exit_code = 2

    def __init__(self, path: str | Path | None, problem: str):
        self.path = None if path is None else Path(path)
        self.problem = problem
        msg = problem if path is None else f"{path}: {problem}"
        super().__init__(msg)


class RejectedError(BatlocError):
    """A result refused by the quality gates (exit code 3). ``reasons`` lists why."""

    exit_code = 3

    def __init__(self, reasons: list[str]):
        self.reasons = list(reasons)
        super().__init__("; ".join(self.reasons) or "rejected by the quality gates")
