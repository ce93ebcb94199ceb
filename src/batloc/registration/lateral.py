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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..transforms import kabsch

__all__ = ["LateralConfig", "LateralResult", "remove_sideways_sliding"]


class LateralConfig(BaseModel):
    """Settings of the sideways-sliding correction.

    Each field's meaning and unit is its ``Field(description=...)``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(True, description="remove the sideways sliding (across the stack axis) that the "
                          "non-rigid fit leaves at the support points")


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


def remove_sideways_sliding(points_before, points_after, normals, axis, model_before, model_after
                            ) -> LateralResult:
    """Keep only the axial and the face-normal lateral part of each point's non-rigid displacement.

    Parameters
    ----------
    points_before : array_like, shape (K, 3)
        Support points on the posed reference (camera frame, mm), before the deformation.
    points_after : array_like, shape (K, 3)
        The same points after the fine stage.
    normals : array_like, shape (K, 3)
        Surface normals at ``points_before`` (camera frame; sign free).
    axis : array_like, shape (3,)
        The stack axis, camera frame.
    model_before, model_after : array_like, shape (M, 3)
        Model points before and after the deformation (rows matching): they define the rigid
        part of the deformation.

    Returns
    -------
    LateralResult
    """
    a = np.asarray(axis, float)
    a = a / np.linalg.norm(a)
    P0 = np.asarray(points_before, float).reshape(-1, 3)
    P1 = np.asarray(points_after, float).reshape(-1, 3)
    n = np.asarray(normals, float).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    T = kabsch(model_before, model_after)
    base = P0 @ T[:3, :3].T + T[:3, 3]
    n = n @ T[:3, :3].T  # the normals turn with the rigid part
    d = P1 - base
    da = d @ a
    d_lat = d - np.outer(da, a)
    n_lat = n - np.outer(n @ a, a)
    keep = np.einsum("ij,ij->i", d_lat, n_lat)[:, None] * n_lat
    out = base + np.outer(da, a) + keep
    return LateralResult(out, np.linalg.norm(d_lat - keep, axis=1), T)
