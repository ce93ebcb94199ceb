"""Detect the board in every capture of a captures folder (two threads: OpenCV and NumPy
release the GIL)."""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

from ..io import CaptureSet
from ._board import BoardDetection, detect_board
from ._config import BoardConfig

__all__ = ["detect_all"]


def detect_all(captures: CaptureSet, config: BoardConfig, workers: int = 2) -> list[BoardDetection]:
    """One :class:`BoardDetection` per capture file, in order.

    Raises
    ------
    InputError
        For the first capture that is unreadable or where the board is not found (naming it).
    """

    def one(i: int) -> BoardDetection:
        xyz, rgb = captures.load(i)
        return detect_board(xyz, rgb, captures.board, config=config, path=captures.files[i])

    if workers <= 1 or len(captures) < 2:
        return [one(i) for i in range(len(captures))]
    with ThreadPoolExecutor(max_workers=workers) as ex:
        return list(ex.map(one, range(len(captures))))
