"""No sideways sliding: the last correction of the support points after the fine stage.

A swelling module deforms in two ways only: along the stack (cells change thickness: the
along-stack step's business) and outward, where a side face bulges along its own normal. Nothing
slides sideways along a face, and a face across the stack (an end plate, a terminal top) does
not move sideways at all. BCPD's smooth field does not know this: a large flat face has nothing
that pins it in its own plane, so the field drags it along with the bulging faces nearby (on the
twin, a pouch module's top plate moved 2 mm sideways: the one silently wrong case of 167 in
bench/results/fault_campaign.md before this step).

With ``T`` the rigid transform that best fits the whole deformation (Kabsch over the model
points, before and after), each support point's non-rigid displacement
``d = p_deformed - T p`` is split into its axial part (kept) and its lateral part, of which only
the component along the lateral part of the surface normal is kept::

    p' = T p + (d . a) a + (d_lat . n_lat) n_lat,   n_lat = n - (n . a) a

so a side face keeps its bulge, a face across the stack keeps none, an oblique one in between.

With the model's normals given, one more rule of the same physics: **a cross-section moves
along the stack as one plane.** A flat side face has nothing that pins it along the stack, and
the smooth field shears it (on the twin, a prismatic stack lying on its side: a housing side
plate 1.2-2.4 mm off along the stack, ``ok`` points 2.7 mm off). Each support point therefore
takes the along-stack displacement of its cross-section: faces across the stack (cell faces,
grooves, end plates) gather in levels; at each, a plane (a cross-section may tilt) is fitted to
their along-stack displacements; between two levels the two planes are interpolated linearly (a
cell's thickness changes evenly).

(Fitting the rigid part on the in-face motion only, so that a bulge seen on one side cannot
shift it, was tried too: it removed a 1.5 mm vertical offset of a horizontal stack's side plates
but moved the along-stack error up by as much, and cost the vertical pouch modules 0.1 mm of
median error; it is not used.)
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..transforms import apply, kabsch, orthonormal_rows, unit

__all__ = ["LateralConfig", "LateralResult", "remove_sideways_sliding"]


class LateralConfig(BaseModel):
    """Settings of the sideways-sliding correction.

    Each field's meaning and unit is its ``Field(description=...)``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(True, description="remove the sideways sliding (across the stack axis) that the "
                          "non-rigid fit leaves at the support points")
    cross_section_axial: bool = Field(
        True, description="give each support point the along-stack displacement of its cross-section "
        "(measured where faces across the stack show it), not its own")
    band_mm: float = Field(2.5, gt=0.0, description="faces across the stack closer than this (mm) along it "
                           "form one level")
    min_points: int = Field(20, ge=1, description="faces-across points a cross-section needs to be used "
                            "(count)")
    slope_ridge_mm2: float = Field(100.0, ge=0.0, description="damping of a cross-section's tilt (mm^2 per point)")
    across_cos: float = Field(0.7, gt=0.0, le=1.0, description="a model point faces across the stack when "
                              "|n . a| exceeds this")


@dataclass(frozen=True)
class LateralResult:
    """Result of :func:`remove_sideways_sliding` (camera frame, mm).

    Attributes
    ----------
    points : ndarray (K, 3)        corrected support points
    removed_mm : ndarray (K,)      length of the sideways displacement removed from each
    rigid : ndarray (4, 4)         the rigid transform that best fits the deformation
    """

    points: np.ndarray
    removed_mm: np.ndarray
    rigid: np.ndarray


def _cross_section_axial(Q, M, d_model, across, a, cfg: LateralConfig):
    """Along-stack displacement of each query point's cross-section.

    The faces-across model points ``M[across]`` gather in levels along the stack (the cell
    faces, the grooves, the end plates: runs without a gap wider than ``cfg.band_mm``). At each
    level with ``cfg.min_points`` points, their along-stack displacements ``d_model`` get a plane
    ``c0 + c . x_lat`` (least squares, tilt ridge-damped): a cross-section stays plane. A query
    between two levels takes the two planes at its lateral position, interpolated linearly along
    the stack (a cell's thickness changes evenly); beyond the outermost level, that level's
    plane. NaN where no level qualifies."""
    idx = np.flatnonzero(across)
    out = np.full(len(Q), np.nan)
    if len(idx) < cfg.min_points:
        return out
    sm = M[idx] @ a
    order = np.argsort(sm)
    idx, sm = idx[order], sm[order]
    cuts = np.flatnonzero(np.diff(sm) > cfg.band_mm) + 1
    levels = [(float(np.median(sm[g])), idx[g]) for g in np.split(np.arange(len(idx)), cuts)
              if len(g) >= cfg.min_points]
    if not levels:
        return out
    s_lev = np.array([s0 for s0, _ in levels])
    # one plane per level, fitted once about the level's centroid (the ridge damps the tilt only,
    # so the plane does not depend on that origin), evaluated at every query: V[level, query]
    lat = np.eye(3) - np.outer(a, a)
    V = np.empty((len(levels), len(Q)))
    for k, (_, g) in enumerate(levels):
        c = M[g].mean(axis=0)
        A = np.c_[np.ones(len(g)), (M[g] - c) @ lat]
        H = A.T @ A + np.diag([0.0, 1.0, 1.0, 1.0]) * cfg.slope_ridge_mm2 * len(g)
        coef = np.linalg.solve(H, A.T @ d_model[g])
        V[k] = coef[0] + ((Q - c) @ lat) @ coef[1:]
    sq = Q @ a
    k = np.searchsorted(s_lev, sq)
    cols = np.arange(len(Q))
    lo, hi = np.clip(k - 1, 0, len(levels) - 1), np.clip(k, 0, len(levels) - 1)
    span = s_lev[hi] - s_lev[lo]
    w = np.where(span > 0, (sq - s_lev[lo]) / np.where(span > 0, span, 1.0), 0.0)  # beyond the ends: that level
    return (1 - w) * V[lo, cols] + w * V[hi, cols]


def remove_sideways_sliding(points_before, points_after, normals, axis, model_before, model_after,
                            model_normals=None, config: LateralConfig | None = None) -> LateralResult:
    """Keep only the axial and the face-normal lateral part of each point's non-rigid displacement.

    Parameters
    ----------
    points_before : array_like, shape (K, 3)
        Support points on the posed reference (camera frame, mm), before the deformation.
    points_after : array_like, shape (K, 3)
        The same points after the fine stage.
    normals : array_like, shape (K, 3)
        Surface normals at ``points_before`` (camera frame; sign free).
    axis : array_like, shape (3,) or (2, 3)
        The stack axis, camera frame; a second row: a lattice's second direction (cells in a
        holder move along it too, as along the stack: its displacement is kept, and its
        cross-sections move as planes as the stack's do).
    model_before, model_after : array_like, shape (M, 3)
        Model points before and after the deformation (rows matching): they define the rigid
        part of the deformation.
    model_normals : array_like, shape (M, 3), optional
        Normals at ``model_before`` (sign free). Given, each point's along-stack displacement is
        its cross-section's (module docstring; ``config.cross_section_axial``).
    config : LateralConfig, optional

    Returns
    -------
    LateralResult
    """
    A = orthonormal_rows(axis)
    P0 = np.asarray(points_before, float).reshape(-1, 3)
    P1 = np.asarray(points_after, float).reshape(-1, 3)
    n = unit(np.asarray(normals, float).reshape(-1, 3))
    T = kabsch(model_before, model_after)
    base = apply(T, P0)
    n = apply(T, n, rotate_only=True)  # the normals turn with the rigid part
    d = P1 - base
    cfg = config if config is not None else LateralConfig()
    if model_normals is not None and cfg.cross_section_axial:
        Mb = apply(T, np.asarray(model_before, float))
        Mn = unit(apply(T, model_normals, rotate_only=True))
        d_model = np.asarray(model_after, float) - Mb
    out, d_lat, n_lat = base.copy(), d.copy(), n.copy()
    for a in A:
        da = d @ a
        if model_normals is not None and cfg.cross_section_axial:
            cs = _cross_section_axial(base, Mb, d_model @ a, np.abs(Mn @ a) > cfg.across_cos, a, cfg)
            da = np.where(np.isfinite(cs), cs, da)
        out += np.outer(da, a)
        d_lat -= np.outer(d @ a, a)
        n_lat -= np.outer(n @ a, a)
    keep = np.einsum("ij,ij->i", d_lat, n_lat)[:, None] * n_lat
    out += keep
    return LateralResult(out, np.linalg.norm(d_lat - keep, axis=1), T)
