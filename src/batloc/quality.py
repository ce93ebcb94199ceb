"""How well a fit explains the scan, each point's reported sigma, and the result's ``quality``.

:func:`fit_quality` measures a fitted model against the scan; :class:`SeenSigma` counts the
scan points near a camera-frame point and gives its calibrated sigma (the support points' and
the milling paths' alike); :class:`Quality` is the typed ``quality`` record of a result, and
``Quality.to_dict()`` is the result JSON's ``quality`` object (``SPEC.md``, schema
``batloc.localization/2``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ._threads import kd_query, kd_tree
from .contact import ContactRegions, contact_sigma
from .transforms import apply, kabsch, orthonormal_rows
from .types import Cloud
from .uncertainty import calibrated_sigma

__all__ = ["fit_quality", "across_axes", "lateral_deformation", "section_tilt", "stack_irregularity", "stack_strain",
           "vertical_gap", "VerticalGap", "SeenSigma", "Quality"]


@dataclass(frozen=True)
class VerticalGap:
    """How differently a stack's top faces and side faces moved up in the non-rigid fit.

    Attributes
    ----------
    direction : ndarray, shape (3,)
        Unit vector: the up direction across the stack axis (camera frame).
    gap_mm : float
        The difference of the two faces' median upward motion, times the share of up that lies
        across the stack (0 for a vertical stack).
    """

    direction: np.ndarray
    gap_mm: float

    def term(self, normals: np.ndarray | None, n: int) -> np.ndarray:
        """Per point (mm, shape (n,)): the gap times the share of ``direction`` in the point's
        tangent plane (``normals`` (n, 3); None: all of it)."""
        if normals is None:
            return np.full(n, self.gap_mm)
        c = np.asarray(normals, float) @ self.direction
        return self.gap_mm * np.sqrt(np.clip(1.0 - c * c, 0.0, 1.0))


def across_axes(vectors: np.ndarray, axes) -> np.ndarray:
    """The parts of ``vectors`` (n, 3) across the stack axis (and a lattice's second direction:
    ``axes`` (3,) or (k, 3))."""
    v = np.array(vectors, float, copy=True)
    for a in orthonormal_rows(axes):
        v -= np.outer(v @ a, a)
    return v


def lateral_deformation(rigid: np.ndarray, fitted: np.ndarray, axes) -> float:
    """How far the non-rigid fit bends the model across the stack axis, beyond a rigid motion.

    The rigid transform that best fits the motion of the model's points (Kabsch) is taken out;
    what is left, across the stack axis (and a lattice's second direction), is measured at
    every point; the median is returned. A swelling module moves along its stack axis, and only
    its side faces bulge across it, by one to two millimetres at their middle: most of the
    model does not move across the axis at all (twin, 29 accepted good cases in every family
    and fixture: 0.05-1.02 mm, one horizontal prismatic stack 1.55 mm). A fit dragged across
    the axis by something it should not follow does (a horizontal pouch stack on a pallet in
    jaws not given as fixture: 2.02 mm, every weld 1.8 mm off sideways with sigma 0.35 mm,
    held-out case 6868/38).

    Parameters
    ----------
    rigid, fitted : ndarray, shape (M, 3)
        Model points under the rigid pose and after the fit (rows matching; camera frame, mm).
    axes : array_like, shape (3,) or (k, 3)
        The stack axis (and a lattice's second direction).

    Returns
    -------
    float
        Median across-axis residual (mm); 0 for fewer than 3 points.

    Examples
    --------
    A rigid motion leaves nothing; a shear across the axis does:

    >>> rng = np.random.default_rng(0)
    >>> P = rng.uniform(-100, 100, (500, 3))
    >>> R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    >>> round(lateral_deformation(P, P @ R.T + 5.0, [0.0, 0.0, 1.0]), 6)
    0.0
    >>> sheared = P + np.c_[0.03 * P[:, 2], np.zeros((500, 2))]
    >>> 0.5 < lateral_deformation(P, sheared, [0.0, 1.0, 0.0]) < 2.0
    True
    """
    P0 = np.asarray(rigid, float).reshape(-1, 3)
    P1 = np.asarray(fitted, float).reshape(-1, 3)
    if len(P0) < 3:
        return 0.0
    residual = P1 - apply(kabsch(P0, P1), P0)
    return float(np.median(np.linalg.norm(across_axes(residual, axes), axis=1)))


def vertical_gap(rigid: np.ndarray, rigid_normals: np.ndarray, fitted: np.ndarray, up: np.ndarray,
                 stack_axis: np.ndarray, min_points: int = 50) -> VerticalGap | None:
    """What pins a stack lying on its side vertically, and how far the fit leaves that open.

    A side face (its plane holds the up direction) has nothing in the scan that pins it in its
    own plane: the bottom face rests on the support and no view sees it, the along-stack step
    resolves the up direction only when it is the stack axis, the sideways step keeps a face's
    normal motion only. Its height comes from the rigid pose, which the top face (a terminal
    face bulging by 0.1-1.0 mm per cell on the twin) sets. When the non-rigid fit then moves the
    top face up or down by ``t`` and the side faces by ``s``, either the top bulged (the sides
    are right) or the rigid pose was off (the sides are off by about ``t - s``): the scan cannot
    tell, so a side-face point carries ``|t - s|`` in its sigma (held-out campaign 9393,
    horizontal stacks: side-face errors of 0.7-2.4 mm against gaps of 0.3-1.85 mm).

    Parameters
    ----------
    rigid, rigid_normals : ndarray, shape (M, 3)
        Model points under the rigid pose and their outward normals (camera frame).
    fitted : ndarray, shape (M, 3)
        The same points after the non-rigid fit.
    up : ndarray, shape (3,)
        The scene's up direction (camera frame).
    stack_axis : ndarray, shape (3,) or (2, 3)
        The stack axis (and a lattice's second direction: what the along-stack step pins).
    min_points : int
        Fewest points of the top faces and of the side faces.

    Returns
    -------
    VerticalGap or None
        None for a vertical stack or where either kind of face has fewer than ``min_points``.
    """
    u = np.asarray(up, float) / np.linalg.norm(up)
    for a in orthonormal_rows(stack_axis):
        u = u - (u @ a) * a
    w = float(np.linalg.norm(u))
    if w < 1e-3:
        return None
    u /= w
    c = np.asarray(rigid_normals, float) @ u
    up_motion = (np.asarray(fitted, float) - np.asarray(rigid, float)) @ u
    top, side = c > 0.8, np.abs(c) < 0.3
    if top.sum() < min_points or side.sum() < min_points:
        return None
    return VerticalGap(u, w * abs(float(np.median(up_motion[top])) - float(np.median(up_motion[side]))))


def fit_quality(model: np.ndarray, scan: Cloud, scan_tree, gates, *, model_expected: np.ndarray | None = None,
                scan_counted: np.ndarray | None = None) -> dict:
    """How well a fitted model (M, 3) explains a scan, independent of the scan's density.

    ``fit_residual_mm``: median point-to-plane distance of model points to their nearest scan
    point (plain distance where the scan has no normals); ``coverage``: fraction of model points
    with a scan point within ``near`` (point-to-plane) and not farther than the sampling allows;
    ``scan_explained``: the same, from the scan to the model; ``seen_radius_mm``: the radius the
    unseen-region gate uses (``gates.seen_radius_mm``, widened to 2.5 scan spacings for sparse scans).
    ``model_expected`` (bool (M,)): the model points a camera can see (not hidden by a fixture),
    the only ones coverage counts; ``scan_counted`` (bool (N,)): the scan points that should be
    on the module (not the fixture's, not contact regions), the only ones ``scan_explained`` counts.
    """
    S = scan.points
    sub = S[:: max(1, len(S) // 5000)]
    scan_spacing = float(np.median(scan_tree.query(sub, k=2)[0][:, 1]))
    model_tree = kd_tree(model)
    model_spacing = float(np.median(model_tree.query(model[:: max(1, len(model) // 5000)], k=2)[0][:, 1]))
    near = gates.near_mm
    d, j = kd_query(scan_tree, model)
    if scan.normals is not None:
        r = np.abs(np.einsum("ij,ij->i", model - S[j], scan.normals[j]))
    else:
        r = d
    lateral_ok = d <= max(near, 2.0 * scan_spacing)
    covered = (r <= near) & lateral_ok
    exp = np.ones(len(model), bool) if model_expected is None else np.asarray(model_expected, bool)
    coverage = float(np.mean(covered[exp])) if exp.any() else 0.0
    cnt = np.flatnonzero(np.ones(len(S), bool) if scan_counted is None else np.asarray(scan_counted, bool))
    qi = cnt[:: max(1, len(cnt) // 20000)]
    q = S[qi]
    nq = None if scan.normals is None else scan.normals[qi]
    d2, k = kd_query(model_tree, q)
    r2 = d2 if nq is None else np.abs(np.einsum("ij,ij->i", q - model[k], nq))
    explained = float(np.mean((r2 <= near) & (d2 <= max(near, 2.0 * model_spacing)))) if len(q) else 0.0
    return {"fit_residual_mm": float(np.median(r[exp] if exp.any() else r)), "coverage": coverage,
            "scan_explained": explained, "scan_spacing_mm": scan_spacing, "model_spacing_mm": model_spacing,
            "seen_radius_mm": max(gates.seen_radius_mm, 2.5 * scan_spacing)}


def stack_irregularity(points_rigid: np.ndarray, points_fit: np.ndarray, stack_axis: np.ndarray, *,
                       min_points: int = 4, min_span_mm: float = 20.0) -> float:
    """How far the fitted motion along the stack departs from a steady growth (mm).

    Cells grow or shrink each by a few per cent, so the support points' displacement along the
    stack, against their position along it, lies close to a straight line (a uniform growth)
    with the cell-to-cell tolerance as its scatter. A fit that drags part of the module onto
    something else (a clamp it took for the module) breaks that line by far more.

    Parameters
    ----------
    points_rigid, points_fit : ndarray, shape (K, 3)
        Support points under the rigid pose and on the deformed module (one frame, mm).
    stack_axis : ndarray, shape (3,)
        Unit stack axis in that frame.
    min_points, min_span_mm : int, float
        Fewer points, or points spanning less along the stack, give 0 (nothing to compare).

    Returns
    -------
    float
        The largest |residual| of the displacements along the stack from a robust straight line
        (iteratively reweighted least squares, residuals beyond 1 mm down-weighted), mm.

    Examples
    --------
    >>> import numpy as np
    >>> s = np.linspace(0.0, 120.0, 9)[:, None] * np.array([[0.0, 0.0, 1.0]])
    >>> grown = s * 1.1  # a uniform 10 % growth along z
    >>> round(stack_irregularity(s, grown, np.array([0.0, 0.0, 1.0])), 6)
    0.0
    >>> dragged = grown.copy(); dragged[:3, 2] += 9.0  # the three lowest points pulled 9 mm
    >>> stack_irregularity(s, dragged, np.array([0.0, 0.0, 1.0])) > 5.0
    True
    """
    a = np.asarray(stack_axis, float)
    pos = np.asarray(points_rigid, float) @ a
    u = (np.asarray(points_fit, float) - np.asarray(points_rigid, float)) @ a
    if len(pos) < min_points or np.ptp(pos) < min_span_mm:
        return 0.0
    A = np.c_[np.ones_like(pos), pos - pos.mean()]
    return float(np.abs(u - A @ _robust_lstsq(A, u)).max())


def _robust_lstsq(A: np.ndarray, y: np.ndarray, iterations: int = 5) -> np.ndarray:
    """``argmin_c |w (A c - y)|`` by iteratively reweighted least squares, residuals beyond 1 mm
    down-weighted (``w = 1 / max(1, |r|)``): A (n, p), y (n,) -> c (p,)."""
    w = np.ones(len(y))
    for _ in range(iterations):
        c = np.linalg.lstsq(A * w[:, None], y * w, rcond=None)[0]
        w = 1.0 / np.maximum(1.0, np.abs(y - A @ c))
    return c


def _stack_slices(s: np.ndarray, slice_mm: float) -> list[np.ndarray]:
    """The rows of ``s`` (positions along the stack, mm) in each slice ``slice_mm`` thick, from the
    lowest position up (empty slices left out)."""
    k = np.floor((s - s.min()) / slice_mm).astype(np.int64)
    order = np.argsort(k, kind="stable")
    return np.split(order, np.flatnonzero(np.diff(k[order])) + 1)


def stack_strain(model_rigid: np.ndarray, model_fit: np.ndarray, stack_axis: np.ndarray, *,
                 slice_mm: float = 5.0, span_mm: float = 20.0, min_slice_points: int = 20) -> float:
    """The largest strain along the stack that the fit implies over any stretch of ``span_mm`` or
    more (fraction): how much faster than the stack itself the fitted motion along it changes.

    Each cell changes its thickness by at most its tolerance (+-15 %), so between two cross-sections
    of the stack the fitted motion along it changes by at most that fraction of their distance
    (plus the fit's own scatter, small over ``span_mm``). A fit that slid part of a periodic stack
    by a cell pitch (onto a clamp it took for the module, or with the views that tie it missing)
    compresses or stretches a stretch between by far more, while the support points on either side
    still fit the scan and the line of :func:`stack_irregularity` through them departs only a few mm.

    Parameters
    ----------
    model_rigid, model_fit : ndarray, shape (M, 3)
        The model points under the rigid pose and deformed (one frame, mm).
    stack_axis : ndarray, shape (3,)
        Unit stack axis in that frame.
    slice_mm : float
        The cross-sections: slices of the stack this thick, each summarised by the median motion
        along the stack of its model points (a tilt across the axis averages out).
    span_mm : float
        Only cross-sections at least this far apart are compared.
    min_slice_points : int
        Slices with fewer model points are left out.

    Returns
    -------
    float
        ``max |du| / ds`` over the pairs of slices (0 where fewer than two slices are far enough apart).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> m = rng.uniform(0.0, 120.0, size=(6000, 3))
    >>> grown = m * [1.0, 1.0, 1.1]  # a uniform 10 % growth along z
    >>> round(stack_strain(m, grown, np.array([0.0, 0.0, 1.0])), 3)
    0.1
    >>> slid = grown.copy(); slid[m[:, 2] > 60.0, 2] -= 10.0  # the lower half slid back a 10 mm pitch
    >>> round(stack_strain(m, slid, np.array([0.0, 0.0, 1.0])), 2)  # (10 - 2) mm over 20 mm
    0.4
    """
    a = np.asarray(stack_axis, float)
    s = np.asarray(model_rigid, float) @ a
    u = (np.asarray(model_fit, float) - np.asarray(model_rigid, float)) @ a
    if len(s) == 0:
        return 0.0
    kept = [rows for rows in _stack_slices(s, slice_mm) if len(rows) >= min_slice_points]
    pos = np.array([np.median(s[rows]) for rows in kept])
    mot = np.array([np.median(u[rows]) for rows in kept])
    ds = pos[None, :] - pos[:, None]
    far = ds >= span_mm
    if not far.any():
        return 0.0
    return float(np.max(np.abs(mot[None, :] - mot[:, None])[far] / ds[far]))


def section_tilt(model_rigid: np.ndarray, model_fit: np.ndarray, stack_axis: np.ndarray, *,
                 slice_mm: float = 10.0, min_slice_points: int = 60, min_extent_mm: float = 40.0) -> float:
    """How far the fit turns cross-sections of the stack against each other (degrees).

    Cells are flat and pressed between end plates: they swell in thickness, each nearly evenly over
    its face, so the stack's cross-sections stay parallel while it grows. A fit that shears one end
    along the stack (a side no view saw, the field extrapolated there) tilts the sections near it:
    support points on that side move along the stack by millimetres more than on the other, each
    with the sigma of a well-seen point.

    Parameters
    ----------
    model_rigid, model_fit, stack_axis
        As :func:`stack_strain`'s (M, 3), (M, 3), (3,); mm.
    slice_mm : float
        The cross-sections: slices of the stack this thick; in each, the motion along the stack is
        fitted as a plane over the two directions across it and its position along the stack
        (robustly: residuals beyond 1 mm down-weighted); the slope across is the section's tilt.
    min_slice_points, min_extent_mm : int, float
        Slices with fewer model points, or spanning less than ``min_extent_mm`` in either direction
        across the stack (a tilt they cannot tell), are left out.

    Returns
    -------
    float
        The largest angle between two sections' tilts (0 with fewer than two sections).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> m = rng.uniform([-140.0, -60.0, 0.0], [140.0, 60.0, 120.0], size=(20000, 3))
    >>> grown = m * [1.0, 1.0, 1.1]  # a uniform 10 % growth along z
    >>> round(section_tilt(m, grown, np.array([0.0, 0.0, 1.0])), 3)
    0.0
    >>> sheared = grown.copy(); sheared[:, 2] += m[:, 0] * (m[:, 2] / 120.0) * 0.05  # the far end turned ~2.9 deg
    >>> 2.5 < section_tilt(m, sheared, np.array([0.0, 0.0, 1.0])) < 3.0
    True
    """
    a = np.asarray(stack_axis, float)
    a = a / np.linalg.norm(a)
    P = np.asarray(model_rigid, float)
    s = P @ a
    u = (np.asarray(model_fit, float) - P) @ a
    if len(s) == 0:
        return 0.0
    e1 = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    x, y = P @ e1, P @ e2
    slopes = []
    for rows in _stack_slices(s, slice_mm):
        if len(rows) < min_slice_points or min(np.ptp(x[rows]), np.ptp(y[rows])) < min_extent_mm:
            continue
        # the motion's change along the slice itself (the growth within it) is fitted too
        A = np.c_[np.ones(len(rows)), x[rows] - x[rows].mean(), y[rows] - y[rows].mean(), s[rows] - s[rows].mean()]
        slopes.append(_robust_lstsq(A, u[rows])[1:3])
    if len(slopes) < 2:
        return 0.0
    g = np.asarray(slopes)
    diff = np.linalg.norm(g[:, None, :] - g[None, :, :], axis=2).max()
    return float(np.degrees(np.arctan(diff)))


@dataclass(frozen=True)
class SeenSigma:
    """Scan points within the seen radius of camera-frame points, and the sigma to report there.

    Attributes
    ----------
    seen_tree : cKDTree
        Over the scan points that count (contact regions left out).
    seen_radius_mm : float
    rigid : bool
        Rigid stages only: no deformation model, the rigid fit's RMS is the honest error bar
        (the posterior sigma is reported as it is).
    contact : ContactRegions
    config : PipelineConfig
        ``uncertainty`` and ``contact``.
    gap : VerticalGap or None
        A stack lying on its side: what its side faces carry (:func:`vertical_gap`).
    """

    seen_tree: cKDTree
    seen_radius_mm: float
    rigid: bool
    contact: ContactRegions
    config: object
    gap: VerticalGap | None = None

    def __call__(self, X: np.ndarray, s_post: np.ndarray, normals: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For points ``X`` (K, 3) with posterior sigma ``s_post`` (K,) (mm) and outward
        ``normals`` (K, 3; for the vertical gap's share, all of it where None): the scan points
        seen near each (int (K,)), the reported sigma (mm, (K,)) and the distance to the nearest
        contact region (mm, (K,), inf where none)."""
        n_seen = np.array([len(ix) for ix in self.seen_tree.query_ball_point(X, self.seen_radius_mm)], int)
        s = s_post if self.rigid else calibrated_sigma(s_post, n_seen, self.config.uncertainty)
        c_term, c_d = contact_sigma(X, self.contact, self.config.contact)
        var = s ** 2 + c_term ** 2
        if self.gap is not None:
            var = var + (self.config.uncertainty.vertical_gap_scale * self.gap.term(normals, len(var))) ** 2
        return n_seen, np.sqrt(var), c_d


@dataclass(frozen=True)
class Quality:
    """A result's quality record: gate inputs, fit measures and per-gate checks (mm, fractions).

    Field names are the JSON keys, in the JSON's order; :meth:`to_dict` gives the result's
    ``quality`` object. The last five are present only when their step ran (None: left out).

    Attributes
    ----------
    per_point : tuple of dict
        Per support point: ``id``, ``displacement_mm``, ``seen_points``, ``sigma_posterior_mm``,
        ``contact_distance_mm`` (None when there is no contact region), ``hidden_by_fixture``.
    gates : dict
        Every gate's value, limit and outcome (:attr:`batloc.gates.GateReport.checks`).
    acquisition : dict
        Point counts per acquisition stage, its part timings.

    Examples
    --------
    >>> q = Quality(rigid_inliers=40, rigid_inlier_ratio=0.5, rigid_correspondences=80, max_clique_size=40,
    ...             certified=True, flip_margin=0.3, placement_candidate=0, placement_fitness=(0.9,),
    ...             coarse_chosen="teaser", rigid_rmse_mm=0.4, fit_residual_mm=0.2, coverage=0.95,
    ...             scan_explained=0.9, scan_points=20000, scan_points_on_fixture=0, contact_regions=0,
    ...             contact_fraction=0.0, model_points_hidden_by_fixture=0, rigid_flip_margin=0.3,
    ...             scan_spacing_mm=1.0, seen_radius_mm=3.0, max_displacement_mm=1.2,
    ...             max_lateral_displacement_mm=0.3, max_sigma_mm=0.5, points_ok=1, per_point=(), gates={},
    ...             acquisition={}, fine_iterations=42)
    >>> d = q.to_dict()
    >>> d["placement_fitness"], d["fine_iterations"], "stack_correspondences" in d
    ([0.9], 42, False)
    """

    rigid_inliers: int
    rigid_inlier_ratio: float
    rigid_correspondences: int
    max_clique_size: int
    certified: bool | None
    flip_margin: float
    placement_candidate: int
    placement_fitness: tuple
    coarse_chosen: str
    rigid_rmse_mm: float
    fit_residual_mm: float
    coverage: float
    scan_explained: float
    scan_points: int
    scan_points_on_fixture: int
    contact_regions: int
    contact_fraction: float
    model_points_hidden_by_fixture: int
    rigid_flip_margin: float
    scan_spacing_mm: float
    seen_radius_mm: float
    max_displacement_mm: float
    max_lateral_displacement_mm: float
    max_sigma_mm: float
    points_ok: int
    per_point: tuple
    gates: dict
    acquisition: dict
    decided_on_deformed: str | None = None
    fine_iterations: int | None = None
    stack_max_shift_mm: float | None = None
    stack_correspondences: int | None = None
    max_sideways_removed_mm: float | None = None
    focus: dict | None = None
    vertical_gap_mm: float | None = None

    _OPTIONAL = ("decided_on_deformed", "fine_iterations", "stack_max_shift_mm", "stack_correspondences",
                 "max_sideways_removed_mm", "focus", "vertical_gap_mm")

    def to_dict(self) -> dict:
        """The result JSON's ``quality`` object (optional keys only where their step ran)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["placement_fitness"] = list(self.placement_fitness)
        d["per_point"] = [dict(p) for p in self.per_point]
        return {k: v for k, v in d.items() if k not in self._OPTIONAL or v is not None}

    @classmethod
    def of(cls, coarse, gate_inputs, report, fit: dict, *, placement: int, scan_points: int,
           scan_points_on_fixture: int, contact: ContactRegions, hidden_model: np.ndarray, sigma_post: np.ndarray,
           contact_distance_mm: np.ndarray, acquisition: dict, decided_on_deformed: str | None = None,
           deformation: dict | None = None, focus: dict | None = None,
           vertical_gap_mm: float | None = None) -> Quality:
        """From the coarse result, the gate inputs and report, :func:`fit_quality`'s ``fit`` and
        the rest of a run (``deformation``: :attr:`DeformationFit.info`, None for rigid stages)."""
        g = gate_inputs
        disp, lateral, sigma, seen = (g.displacement_mm, g.lateral_displacement_mm, g.sigma_mm, g.seen_points)
        hidden_pts = g.fixture_hidden
        per_point = tuple({"id": pid, "displacement_mm": float(disp[i]), "seen_points": int(seen[i]),
                           "sigma_posterior_mm": float(sigma_post[i]),
                           "contact_distance_mm": float(contact_distance_mm[i])
                           if np.isfinite(contact_distance_mm[i]) else None,
                           "hidden_by_fixture": bool(hidden_pts[i])}
                          for i, pid in enumerate(g.ids))
        return cls(
            rigid_inliers=g.rigid_inliers, rigid_inlier_ratio=g.rigid_inlier_ratio,
            rigid_correspondences=int(coarse.n_correspondences), max_clique_size=int(coarse.max_clique_size),
            certified=g.certified, flip_margin=g.flip_margin, placement_candidate=int(placement),
            placement_fitness=tuple(coarse.placement_fitness), coarse_chosen=coarse.chosen,
            rigid_rmse_mm=g.rigid_rmse_mm, fit_residual_mm=fit["fit_residual_mm"], coverage=fit["coverage"],
            scan_explained=fit["scan_explained"], scan_points=int(scan_points),
            scan_points_on_fixture=scan_points_on_fixture, contact_regions=int(contact.n_regions),
            contact_fraction=float(contact.fraction), model_points_hidden_by_fixture=int(hidden_model.sum()),
            rigid_flip_margin=float(coarse.flip_margin), scan_spacing_mm=fit["scan_spacing_mm"],
            seen_radius_mm=fit["seen_radius_mm"],
            max_displacement_mm=float(disp.max()) if len(disp) else 0.0,
            max_lateral_displacement_mm=float(lateral.max()) if len(lateral) else 0.0,
            max_sigma_mm=float(np.max(sigma)) if len(sigma) else 0.0,
            points_ok=int(sum(s == "ok" for s in report.point_status)), per_point=per_point, gates=report.checks,
            acquisition=acquisition, decided_on_deformed=decided_on_deformed, focus=focus,
            vertical_gap_mm=vertical_gap_mm, **(deformation or {}))
