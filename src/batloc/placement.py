"""How the module stands on the turntable, found from the reference itself.

CAD arrives in whatever frame it was exported in (``../shared/SPEC.md``): nothing about the
reference frame's axes is assumed. Two things are needed from the geometry:

- **Resting orientations** (:func:`resting_candidates`): the directions of the reference that
  can point up when the module rests on the table or in its fixture. They are the stable poses
  of the reference's convex hull (quasi-static probabilities from ``trimesh.poses``, ranked);
  the coarse stage searches yaw (+ a small tilt) under each and keeps the best fit
  (:mod:`batloc.registration.coarse`).
- **The stack axis** (:func:`find_stack_axis`): the direction along which the module's
  cross-sections repeat (cells, grooves between them, terminals, busbars). It is scored on
  the surface samples: along a candidate axis ``a``, the profile of surface area whose normal
  has a component along ``a`` (groove flanks, terminal and busbar faces across the axis) is
  autocorrelated; the axis with the strongest repetition (the highest normalised
  autocorrelation at a lag giving at least three repeats) is the stack axis.

Both can be given instead (:class:`PlacementConfig`, ``batloc localize --reference-up``):
the result says which (``placement.source``: ``"found"`` or ``"given"``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .errors import InputError
from .transforms import unit, unit_vector

__all__ = ["PlacementConfig", "RestingCandidate", "Placement", "resting_candidates", "find_stack_axis",
           "mesh_surface_elements"]


class PlacementConfig(BaseModel):
    """What is known about how the module stands (reference frame; None: found from the geometry)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    reference_up: tuple[float, float, float] | None = Field(
        None, description="the reference direction that points up on the table (object +z; unit vector); None: search "
        "the reference's resting orientations")
    stack_axis: tuple[float, float, float] | None = Field(
        None, description="the reference direction of the cell stack (unit vector); None: found from the geometry")
    max_candidates: int = Field(8, ge=1, description="resting orientations searched, most probable first (count)")
    min_probability: float = Field(0.005, ge=0, le=1, description="resting orientations less probable "
                                   "than this are not searched (probability)")


@dataclass(frozen=True)
class RestingCandidate:
    """One way the module can stand: ``up`` (3,) is the reference direction pointing up (unit);
    ``probability`` is the convex hull's quasi-static probability of resting so (0 when given)."""

    up: np.ndarray
    probability: float


@dataclass(frozen=True)
class Placement:
    """How the module stood, as the pipeline found (or was told) it.

    Attributes
    ----------
    reference_up : ndarray, shape (3,)
        Unit reference direction along object +z, as registered (tilt included).
    stack_axis : ndarray, shape (3,)
        Unit reference direction of the cell stack.
    source : {"found", "given"}
    candidate : int
        Index of the resting candidate that won (into the reference's candidates).
    stack_periodicity : float
        The stack axis's repetition score (normalised autocorrelation, NaN when given).
    """

    reference_up: np.ndarray
    stack_axis: np.ndarray
    source: str
    candidate: int = 0
    stack_periodicity: float = float("nan")

    def to_dict(self) -> dict:
        return {"reference_up": [float(v) for v in self.reference_up],
                "stack_axis": [float(v) for v in self.stack_axis], "source": self.source}


def resting_candidates(points: np.ndarray, config: PlacementConfig | None = None) -> tuple[RestingCandidate, ...]:
    """The reference directions that can point up, most probable first.

    Parameters
    ----------
    points : ndarray, shape (N, 3), mm
        Mesh vertices or reference samples (reference frame).
    config : PlacementConfig, optional
        With ``reference_up`` given, that direction is the only candidate.

    Returns
    -------
    tuple of RestingCandidate
        Stable poses of the convex hull (``trimesh.poses.compute_stable_poses``, centre of mass
        at the hull's centroid, no noise), at most ``max_candidates``, each at least
        ``min_probability``; near-duplicates (within 5 degrees) merged.
    """
    cfg = config or PlacementConfig()
    if cfg.reference_up is not None:
        return (RestingCandidate(unit_vector(cfg.reference_up, "reference_up"), 0.0),)
    import trimesh

    P = np.asarray(points, dtype=float)
    if len(P) > 200_000:
        P = P[np.random.default_rng(0).choice(len(P), 200_000, replace=False)]
    try:
        hull = trimesh.convex.convex_hull(P)
        transforms, probs = trimesh.poses.compute_stable_poses(hull, sigma=0.0, n_samples=1)
    except Exception as e:  # qhull on degenerate input (a flat or linear cloud)
        raise InputError(None, f"the reference has no volume to stand on ({type(e).__name__}): "
                         "is it a flat or one-dimensional cloud?") from None
    out: list[RestingCandidate] = []
    for T, p in sorted(zip(transforms, probs), key=lambda x: -x[1]):
        up = np.asarray(T)[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        if p < cfg.min_probability or any(float(up @ c.up) > np.cos(np.radians(5.0)) for c in out):
            continue
        out.append(RestingCandidate(unit(up), float(p)))
        if len(out) >= cfg.max_candidates:
            break
    if not out:
        raise InputError(None, "the reference has no stable resting orientation")
    return tuple(out)


def _principal_axes(P: np.ndarray) -> np.ndarray:
    c = P - P.mean(axis=0)
    _, _, vt = np.linalg.svd(c[:: max(1, len(c) // 50_000)], full_matrices=False)
    return vt


def _periodicity(t: np.ndarray, w: np.ndarray, bin_mm: float, min_lag_mm: float, smooth_mm: float) -> float:
    """Highest normalised autocorrelation of the weighted profile of ``t`` at a lag past its first
    zero crossing that repeats at least three times inside the profile (the end 4 % on each
    side, where the end faces are, left out)."""
    lo, hi = np.percentile(t, [0.2, 99.8])
    L = hi - lo
    if L < 4 * min_lag_mm:
        return 0.0
    a, b = lo + 0.04 * L, hi - 0.04 * L
    keep = (t > a) & (t < b)
    nb = max(8, int(np.ceil((b - a) / bin_mm)))
    s = np.bincount(np.clip(((t[keep] - a) / bin_mm).astype(int), 0, nb - 1), weights=w[keep], minlength=nb)
    # smooth over the sampling (a voxel-thinned sampling is itself periodic at its spacing)
    g = max(1.0, smooth_mm / bin_mm)
    xs = np.arange(-int(3 * g), int(3 * g) + 1)
    s = np.convolve(s, np.exp(-0.5 * (xs / g) ** 2), mode="same")
    # remove the slow trend (a profile's overall shape is not repetition)
    k = max(3, int(round(3 * min_lag_mm / bin_mm)) | 1)
    if len(s) > 2 * k:
        pad = np.pad(s, k // 2, mode="edge")
        s = s - np.convolve(pad, np.ones(k) / k, mode="valid")[: len(s)]
    x = s - s.mean()
    n = len(x)
    if n < 8 or not np.any(x):
        return 0.0
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    ac = ac / ac[0] * n / np.maximum(n - np.arange(n), 1)  # unbiased: each lag's sum has fewer terms
    # a repetition is a peak after the profile has decorrelated (past the first zero crossing):
    # a smooth profile stays correlated at short lags without repeating anything
    hi_lag = int(n // 3)
    below = np.flatnonzero(ac[:hi_lag] < 0.0)
    lo_lag = max(int(np.ceil(min_lag_mm / bin_mm)), int(below[0]) if len(below) else hi_lag)
    if hi_lag <= lo_lag:
        return 0.0
    return float(np.max(ac[lo_lag:hi_lag]))


def mesh_surface_elements(vertices: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Triangle centroids (F, 3), unit normals (F, 3) and areas (F,) of a mesh: the exact surface
    elements :func:`find_stack_axis` can take instead of samples."""
    V = np.asarray(vertices, float)
    F = np.asarray(triangles, np.int64)
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    cr = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cr, axis=1)
    ok = area2 > 1e-12
    return (a + b + c)[ok] / 3.0, cr[ok] / area2[ok, None], 0.5 * area2[ok]


def find_stack_axis(points: np.ndarray, normals: np.ndarray, extra_axes: np.ndarray | None = None, *,
                    weights: np.ndarray | None = None, bin_mm: float = 0.5, min_lag_mm: float = 4.0,
                    spacing_mm: float = 1.0) -> tuple[np.ndarray, float, dict]:
    """The direction along which the module's cross-sections repeat.

    Parameters
    ----------
    points, normals : ndarray, shape (N, 3)
        Surface samples (mm) and their unit normals (any sign), reference frame.
    extra_axes : ndarray, shape (K, 3), optional
        More candidate directions (e.g. the resting candidates' up vectors) besides the three
        principal axes of the samples.
    weights : ndarray, shape (N,), optional
        Surface area each point stands for (mesh triangles: :func:`mesh_surface_elements`);
        default equal (uniform samples).
    bin_mm : float
        Profile resolution.
    min_lag_mm : float
        Shortest repeat considered (a cell is thicker than this; at least 3 sample spacings).
    spacing_mm : float
        The samples' spacing: the profile is smoothed over it.

    Returns
    -------
    axis : ndarray, shape (3,)
        Unit vector (sign: toward the larger extent of the samples from their centroid; a stack
        has no preferred sign).
    score : float
        Its repetition score.
    scores : dict
        Every candidate's score, keyed by the rounded axis.
    """
    P = np.asarray(points, float)
    N = np.asarray(normals, float)
    W = np.ones(len(P)) if weights is None else np.asarray(weights, float)
    if len(P) > 300_000:
        sel = np.random.default_rng(1).choice(len(P), 300_000, replace=False)
        P, N, W = P[sel], N[sel], W[sel]
    axes = list(_principal_axes(P))
    if extra_axes is not None:
        for a in np.asarray(extra_axes, float).reshape(-1, 3):
            a = unit(a)
            if all(abs(float(a @ b)) < np.cos(np.radians(8.0)) for b in axes):
                axes.append(a)
    best, best_s, scores = axes[0], -np.inf, {}
    for a in axes:
        c = np.abs(N @ a)
        s = _periodicity(P @ a, W * c * c, bin_mm, max(min_lag_mm, 3 * spacing_mm), spacing_mm)
        scores[tuple(np.round(a, 3))] = s
        if s > best_s:
            best, best_s = a, s
    # refine: the faces across the stack (end plates, terminal and cell faces) have normals along
    # it; their normal tensor's principal direction is the axis (the candidates above are only
    # principal axes of the mass or hull faces, which terminals and straps tilt by degrees)
    for _ in range(2):
        m = np.abs(N @ best) > np.cos(np.radians(10.0))
        if m.sum() < 6:
            break
        w, v = np.linalg.eigh((N[m] * W[m, None]).T @ N[m])
        best = v[:, -1] * np.sign(v[:, -1] @ best)
    t = (P - P.mean(axis=0)) @ best
    if abs(t.max()) < abs(t.min()):
        best = -best
    return unit(best), float(best_s), scores
