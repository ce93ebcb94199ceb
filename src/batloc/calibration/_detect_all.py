"""Detect the board in every capture of a captures folder (two threads: OpenCV and NumPy
release the GIL)."""
from __future__ import annotations

import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..errors import InputError
from ..types import CaptureSet
from ._board import BoardDetection, detect_board
from ._config import BoardConfig

log = logging.getLogger(__name__)

__all__ = ["detect_all"]


def detect_all(captures: CaptureSet, config: BoardConfig, *, skip_undetected: bool = False,
               workers: int = 2) -> tuple[list[int], list[BoardDetection], list[Path]]:
    """Detect the board in each capture file, in order.

    Parameters
    ----------
    captures : CaptureSet
    config : BoardConfig
    skip_undetected : bool
        Drop (and log) captures where the board is not found instead of raising.
    workers : int

    Returns
    -------
    used : list of int
        Indices of the captures with a detection.
    detections : list of BoardDetection
        One per used capture.
    skipped : list of Path
        Files dropped (only with ``skip_undetected``).

    Raises
    ------
    InputError
        For the first capture that is unreadable, or (without ``skip_undetected``) where the
        board is not found, naming the file.
    """

    def one(i: int):
        xyz, rgb = captures.load(i)
        try:
            return detect_board(xyz, rgb, captures.board, config=config, path=captures.files[i])
        except InputError as e:
            if not skip_undetected:
                raise
            log.warning("skipping %s", e)
            return None

    if workers <= 1 or len(captures) < 2:
        found = [one(i) for i in range(len(captures))]
    else:
        with ThreadPoolExecutor(max_workers=workers) as ex:
            found = list(ex.map(one, range(len(captures))))
    used = [i for i, d in enumerate(found) if d is not None]
    skipped = [captures.files[i] for i, d in enumerate(found) if d is None]
    return used, [found[i] for i in used], skipped
