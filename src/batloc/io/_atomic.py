"""Atomic writes: every output goes to a temporary file beside the target, then is renamed onto it,
so no half-written file is ever left behind; several outputs written as one unit
(:func:`write_together`); an advisory lock for a run's outputs (:func:`output_lock`)."""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = ["atomic_path", "write_text_atomic", "write_json_atomic", "output_lock", "write_together"]


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``path`` (same suffix); rename it onto ``path`` on success.

    On any exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=path.parent or ".")
    os.close(fd)
    tmp = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_text_atomic(path: str | Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.bool_,)):
        return bool(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def write_json_atomic(path: str | Path, obj) -> None:
    write_text_atomic(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


@contextlib.contextmanager
def output_lock(out: str | Path) -> Iterator[Path]:
    """Hold an advisory lock on ``OUT.lock`` (``fcntl.flock``, non-blocking) while a run writes ``out``.

    Parameters
    ----------
    out : str or Path
        The run's main output; the lock file ``str(out) + ".lock"`` sits beside it and is removed on exit.

    Raises
    ------
    InputError
        Another process holds the lock: another run is writing the same output.
    """
    import fcntl

    from ..errors import InputError

    out = Path(out)
    lock = Path(str(out) + ".lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise InputError(lock, f"another batloc run is writing {out}; wait for it to end or give "
                             "another --out") from None
        try:  # the holder may have removed the file between our open and our lock: lock the new one
            if os.stat(lock).st_ino == os.fstat(fd).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    try:
        yield lock
    finally:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()
        os.close(fd)


def write_together(items) -> None:
    """Write several outputs as one unit: all appear, or none does and what was there is kept.

    Each output is first written aside, into a hidden staging folder beside its target; only when
    every one is written are they renamed into place (files atomically, folders after moving the old
    one aside). On any exception, Ctrl-C included, what this call placed is taken back, the previous
    outputs are restored and the staging folders removed; then the exception propagates.

    Parameters
    ----------
    items : sequence of (Path, callable)
        Target path (a file, or a folder such as a report) and a function that writes the output at
        the path it is given (a fresh path with the target's name). Placed in the order given.
    """
    import shutil

    staged: list[tuple[Path, Path, Path]] = []  # (target, written, staging folder)
    placed: list[tuple[Path, Path | None]] = []  # (target, backup of what was there)
    try:
        for target, write in items:
            target = Path(target)
            target.parent.mkdir(parents=True, exist_ok=True)
            stage = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".partial", dir=target.parent))
            staged.append((target, stage / target.name, stage))
            write(stage / target.name)
        for target, new, stage in staged:
            backup = None
            if target.is_dir() and not target.is_symlink():
                backup = stage / ".previous"
                os.replace(target, backup)
            elif target.exists():
                backup = stage / ".previous"
                os.link(target, backup)  # keep the old file; the replace below is atomic
            placed.append((target, backup))
            os.replace(new, target)
    except BaseException:
        for target, backup in reversed(placed):
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target, ignore_errors=True)
            if backup is not None:
                os.replace(backup, target)
            elif target.exists() or target.is_symlink():
                target.unlink()
        raise
    finally:
        for _, _, stage in staged:
            shutil.rmtree(stage, ignore_errors=True)
