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
  autocorrelation at a lag giving at least three repeats) is the stack axis. Round cells in a
  holder repeat along two directions (a lattice, :func:`find_stack_axes`): the second is kept
  too, and the fine stage's corrections run along both.

Both can be given instead (:class:`PlacementConfig`, ``batloc localize --reference-up``):
the result says which (``placement.source``: ``"found"`` or ``"given"``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .errors import InputError
from .transforms import unit, unit_vector

__all__ = ["PlacementConfig", "RestingCandidate", "Placement", "StackAxes", "resting_candidates", "find_stack_axis",
           "find_stack_axes", "mesh_surface_elements"]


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
    # one large face (an end plate's inner face behind a holder, a base) must not outweigh the
    # repeating ones: no bin counts more than the 90th percentile of the occupied bins
    occupied = s[s > 0]
    if len(occupied):
        s = np.minimum(s, np.percentile(occupied, 90.0))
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


@dataclass(frozen=True)
class StackAxes:
    """What :func:`find_stack_axes` found (reference frame).

    Attributes
    ----------
    axis : ndarray, shape (3,)
        Unit stack axis (sign: toward the larger extent of the samples from their centroid; a
        stack has no preferred sign).
    score : float
        Its repetition score (normalised autocorrelation).
    lattice_axis : ndarray, shape (3,) or None
        A second direction, across ``axis``, along which the cross-sections repeat as strongly
        (cells in a holder: rows and columns); None for a stack of cells.
    lattice_score : float
        Its repetition score (NaN when None).
    scores : dict
        Every candidate direction's score, keyed by the rounded axis.
    """

    axis: np.ndarray
    score: float
    lattice_axis: np.ndarray | None
    lattice_score: float
    scores: dict


def _along_faces(N: np.ndarray, W: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The faces across ``a`` (end plates, cell and terminal faces) have normals along it: their
    normal tensor's principal direction is the axis itself (a candidate is only a principal axis
    of the mass or a hull face's normal, which terminals and straps tilt by degrees)."""
    for _ in range(2):
        m = np.abs(N @ a) > np.cos(np.radians(10.0))
        if m.sum() < 6:
            break
        w, v = np.linalg.eigh((N[m] * W[m, None]).T @ N[m])
        a = v[:, -1] * np.sign(v[:, -1] @ a)
    return unit(a)


def _round_share(N: np.ndarray, W: np.ndarray, a1: np.ndarray, a3: np.ndarray) -> float:
    """Share of the area whose normal lies across ``a3`` (within 11.5 degrees) but along neither
    ``a1`` nor ``a3 x a1`` (by more than 25 degrees): round cells whose axes run along ``a3``."""
    a2 = unit(np.cross(a3, a1))
    m = (np.abs(N @ a3) < 0.2) & (np.abs(N @ a1) < 0.9) & (np.abs(N @ a2) < 0.9)
    return float(W[m].sum() / W.sum())


def _lattice(N: np.ndarray, W: np.ndarray, axis: np.ndarray, across: list, min_share: float):
    """The two lattice directions of round cells in a holder, or None.

    The cells' axis ``a3`` is the candidate across ``axis`` around which most area is round
    (:func:`_round_share` at least ``min_share``), refined as the direction the round faces'
    normals are all across (their normal tensor's least eigenvector). The two lattice directions
    lie across it, at the angle where the flat faces across them (end plates, holder sides,
    strips; their angles folded by 90 degrees, the two directions being at right angles) have the
    most area."""
    if not across:
        return None
    a3 = max(across, key=lambda c: _round_share(N, W, unit(axis - (axis @ c) * c), c))
    e1 = unit(axis - (axis @ a3) * a3)
    if _round_share(N, W, e1, a3) < min_share:
        return None
    m = np.abs(N @ a3) < 0.2
    a3 = np.linalg.eigh((N[m] * W[m, None]).T @ N[m])[1][:, 0]
    e1 = unit(axis - (axis @ a3) * a3)
    e2 = unit(np.cross(a3, e1))
    m = np.abs(N @ a3) < 0.05
    th = np.mod(np.arctan2(N[m] @ e2, N[m] @ e1), np.pi / 2)
    nb = 360  # 0.25 degree bins over the fold
    h = np.bincount(np.minimum((th / (np.pi / 2) * nb).astype(int), nb - 1), weights=W[m], minlength=nb)
    h = h + np.roll(h, 1) + np.roll(h, -1)
    t0 = (np.argmax(h) + 0.5) * (np.pi / 2) / nb
    near = np.abs(np.angle(np.exp(4j * (th - t0)))) / 4 < np.radians(0.5)  # the peak's faces, to the exact angle
    t0 += float(np.angle(np.sum(W[m][near] * np.exp(4j * (th[near] - t0))))) / 4
    t0 = t0 - np.pi / 2 if t0 > np.pi / 4 else t0  # the lattice direction nearest ``axis``
    a1 = unit(np.cos(t0) * e1 + np.sin(t0) * e2)
    return a1, unit(np.cross(a3, a1))


def _signed(P: np.ndarray, a: np.ndarray) -> np.ndarray:
    t = (P - P.mean(axis=0)) @ a
    return -a if abs(t.max()) < abs(t.min()) else a


def find_stack_axes(points: np.ndarray, normals: np.ndarray, extra_axes: np.ndarray | None = None, *,
                    weights: np.ndarray | None = None, bin_mm: float = 0.5, min_lag_mm: float = 4.0,
                    spacing_mm: float = 1.0, lattice_min_share: float = 0.08, lattice_min_score: float = 0.5,
                    axis: np.ndarray | None = None) -> StackAxes:
    """The direction along which the module's cross-sections repeat, and a second one where they
    repeat across it too (a lattice).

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
    lattice_min_share : float
        Round cells in a holder make a lattice when at least this share of the surface area is
        round about one direction across the stack axis (the cells' axis). On 23 designs of the
        twin (the campaign's 5 module types, 6 pouch, 6 prismatic and 6 cylindrical ones drawn by
        ``ModuleSpec.draw``; bench/results/stack_axis_survey.md): at most 0.028 for the 16 cell
        stacks, 0.16-0.18 for the 7 holders.
    lattice_min_score : float
        Least repetition score of the second lattice direction.
    axis : ndarray, shape (3,), optional
        The stack axis, given: only the lattice direction is searched.

    Returns
    -------
    StackAxes

    Notes
    -----
    The repetition score cannot tell a lattice from a stack: a stack's best direction across
    scores 0.5-0.9 depending on a degree of tilt. Round cells can: a lattice is declared from
    their shape (:func:`_lattice`), and its two directions are both kept (the along-stack step
    and the sideways correction run along both). The stack axis is then the lattice direction
    across which the module has the most flat area (its end plates): the one a holder is
    clamped along.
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
    lag = max(min_lag_mm, 3 * spacing_mm)

    def score(a: np.ndarray) -> float:
        c = np.abs(N @ a)
        return _periodicity(P @ a, W * c * c, bin_mm, lag, spacing_mm)

    scores = {tuple(np.round(a, 3)): score(a) for a in axes}
    if axis is None:
        best = max(axes, key=lambda a: scores[tuple(np.round(a, 3))])
        best_s = scores[tuple(np.round(best, 3))]
        best = _along_faces(N, W, best)
    else:
        best, best_s = unit(np.asarray(axis, float)), float("nan")
    second, second_s = None, float("nan")
    lat = _lattice(N, W, best, [a for a in axes if abs(float(a @ best)) < np.cos(np.radians(80.0))],
                   lattice_min_share)
    if lat is not None:
        a1, a2 = lat
        if axis is None:
            # the lattice's stack axis: across the end plates (the most flat area)
            flat = [float(np.sum(W[np.abs(N @ a) > np.cos(np.radians(1.0))])) for a in (a1, a2)]
            first, other = (a1, a2) if flat[0] >= flat[1] else (a2, a1)
        else:
            first = best
            other = a2 if abs(float(a2 @ best)) < abs(float(a1 @ best)) else a1
            other = unit(other - (other @ best) * best)
        other_s = score(other)
        if other_s >= lattice_min_score:  # else: round parts that do not repeat across the stack
            second, second_s = _signed(P, other), other_s
            if axis is None:
                best, best_s = first, score(first)
    return StackAxes(_signed(P, best), float(best_s), second, float(second_s), scores)


def find_stack_axis(points: np.ndarray, normals: np.ndarray, extra_axes: np.ndarray | None = None, *,
                    weights: np.ndarray | None = None, bin_mm: float = 0.5, min_lag_mm: float = 4.0,
                    spacing_mm: float = 1.0) -> tuple[np.ndarray, float, dict]:
    """The direction along which the module's cross-sections repeat: :func:`find_stack_axes`'s
    ``(axis, score, scores)`` (parameters as there)."""
    r = find_stack_axes(points, normals, extra_axes, weights=weights, bin_mm=bin_mm, min_lag_mm=min_lag_mm,
                        spacing_mm=spacing_mm)
    return r.axis, r.score, r.scores
