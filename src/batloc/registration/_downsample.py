"""Downsampling for BCPD++ and the reference's ``-D`` syntax (private).

``-D`` takes ``"W,n,r"``: ``W`` is which set (``X`` target, ``Y`` source, ``B`` both),
``n`` how many points to keep, ``r`` a voxel size in normalised units (0: uniform random).
With ``r > 0`` each point is drawn with probability inversely proportional to the number of
points in its voxel, so that the sample is about uniform over the surface whatever the
input density. Unlike the reference (which draws with replacement), points are drawn without
replacement, so every kept point is distinct.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from ..transforms import grid_keys

#: a voxel count table (``np.bincount``) is used up to this many cells per point, else a sort
MAX_TABLE_CELLS_PER_POINT = 16


@njit(cache=True, nogil=True)
def _voxel_keys_3d(P, voxel):  # pragma: no cover (compiled)
    """What ``grid_keys(floor((P - min P) / voxel))`` gives for (N, 3) points, in two passes (the
    extent, then the keys) without NumPy's (N, 3) temporaries and its slow reductions over the
    short axis (``P.min(axis=0)`` alone took 5 ms of a 157,000-point scan's 33 ms). The largest
    cell is the largest point's: ``floor((p - lo) / voxel)`` does not decrease with ``p``."""
    n = P.shape[0]
    lo = P[0].copy()
    hi = P[0].copy()
    for i in range(1, n):
        for d in range(3):
            lo[d] = min(lo[d], P[i, d])
            hi[d] = max(hi[d], P[i, d])
    dims = np.empty(3, np.int64)
    for d in range(3):
        dims[d] = np.int64(np.floor((hi[d] - lo[d]) / voxel)) + 1
    keys = np.empty(n, np.int64)
    for i in range(n):
        c0 = np.int64(np.floor((P[i, 0] - lo[0]) / voxel))
        c1 = np.int64(np.floor((P[i, 1] - lo[1]) / voxel))
        c2 = np.int64(np.floor((P[i, 2] - lo[2]) / voxel))
        keys[i] = (c0 * dims[1] + c1) * dims[2] + c2
    return keys, dims


def _voxel_counts(P: np.ndarray, voxel: float) -> np.ndarray:
    """Points in each point's voxel of side ``voxel`` (grid anchored at the points' minimum), (N,)."""
    if P.ndim == 2 and P.shape[1] == 3:
        key, dims = _voxel_keys_3d(np.ascontiguousarray(P, dtype=np.float64), float(voxel))
        if int(dims[0]) * int(dims[1]) * int(dims[2]) <= MAX_TABLE_CELLS_PER_POINT * len(P):  # Python ints
            return np.bincount(key)[key]
    else:
        _, key, _ = grid_keys(np.floor((P - P.min(axis=0)) / voxel).astype(np.int64))
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    return counts[inv.ravel()]


@dataclass(frozen=True)
class DownsampleSpec:
    which: str      # "X", "Y" or "B"
    n: int
    voxel: float

    @property
    def target(self) -> bool:
        return self.which in ("X", "B")

    @property
    def source(self) -> bool:
        return self.which in ("Y", "B")


def parse_downsample(spec: str) -> DownsampleSpec:
    """Parse ``"B,5000,0.02"`` (which, count, voxel size); raises ValueError with a hint."""
    parts = [p.strip() for p in str(spec).split(",")]
    if len(parts) not in (2, 3) or parts[0].upper() not in ("X", "Y", "B"):
        raise ValueError(f"downsample spec {spec!r} must look like 'B,5000,0.02' "
                         "(X|Y|B, number of points, voxel size)")
    try:
        n = int(parts[1])
        r = float(parts[2]) if len(parts) == 3 else 0.0
    except ValueError:
        raise ValueError(f"downsample spec {spec!r}: count must be an integer and voxel size "
                         "a number, e.g. 'B,5000,0.02'") from None
    if n < 1 or r < 0:
        raise ValueError(f"downsample spec {spec!r}: need count >= 1 and voxel size >= 0")
    return DownsampleSpec(parts[0].upper(), n, r)


def downsample_indices(P: np.ndarray, n: int, voxel: float, rng: np.random.Generator) -> np.ndarray:
    """Indices (sorted, distinct) of ``min(n, len(P))`` points of ``P`` (N, D).

    ``voxel > 0``: probability of each point ~ 1 / (points in its voxel of side ``voxel``).
    """
    N = len(P)
    if n >= N:
        return np.arange(N)
    if voxel > 0:
        # one integer per voxel (no overflow below 2^63 cells)
        w = 1.0 / _voxel_counts(P, voxel)
        w /= w.sum()
        idx = rng.choice(N, size=n, replace=False, p=w)
    else:
        idx = rng.choice(N, size=n, replace=False)
    return np.sort(idx)
