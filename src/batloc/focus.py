"""Focus on the operation at hand: register finely only where the selected support points are.

The robot mills one operation at a time (a few welds at one end, one busbar cut). ``--only``
names the support points that operation needs; the coarse stage (TEASER++ over the whole
module) and the placement decision stay whole-module, so a focus never changes the rigid pose or
whether the module is accepted on it. The fine stage then runs in two steps
(:func:`focus_fine_stage`, the pipeline's hook):

1. a sparse pass over the whole module (``focus.whole_points`` model points, every step of the
   full run: BCPD++, the along-stack step, the sideways correction). The corrections need the
   whole stack: the along-stack displacement in the middle of a stack is the sum of every cell's
   swelling between there and the ends, and the sideways correction takes the whole deformation's
   rigid part. Registered alone from the rigid pose, a region lost both (twin: a side path along
   a horizontal prismatic stack came out 20-30 mm off);
2. the **focus region** at the full run's density, started from the sparse field: the posed
   reference points within ``margin_mm`` of a selected point or of a selected path's segments,
   and the scan points within ``margin_mm`` of the sparse pass's estimates (so both crops cut the
   same piece of the deformed module). BCPD++'s point budget scales with the region's share of
   the model, its normalised lengths are rescaled so the kernel is as wide in mm as in the full
   run (the fine stage normalises by the scan's spread, which a crop shrinks), and it has no
   rigid part of its own and a sharp start (``region_gamma``): a strip of a flat face has nothing
   that pins it in its plane. The along-stack step and the sideways correction then run on the
   region (knots every few mm from local correspondences; the cross-section levels around each
   point).

The margin was measured (bench/results/only_margins.md), the speed and accuracy against the full
run too (bench/results/only.md).

Selection syntax (:func:`parse_selection`): comma-separated names; a bare name or ``id:NAME`` is
a support point id, ``path:NAME`` a milling path (every point of it, in order). A path is in the
result's ``paths`` only when the selection holds all of its points; a point picked alone out of
a path is reported as a point (its path is not followed).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ._threads import kd_query, kd_tree
from .errors import InputError
from .types import Cloud, SupportPoints

__all__ = ["FocusConfig", "Selection", "parse_selection", "select_points", "FocusRegion", "focus_region",
           "focused_config", "FocusedFit", "start_focus", "focus_fine_stage"]

PATH_PREFIX = "path:"
ID_PREFIX = "id:"


class FocusConfig(BaseModel):
    """Settings of ``--only`` (the focus on the selected support points).

    Each field's meaning and unit is its ``Field(description=...)``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    only: tuple[str, ...] | None = Field(
        None, description="the selection: support point ids (bare or 'id:NAME') and milling paths "
        "('path:NAME'); only these appear in the result and only the region around them is registered "
        "finely (None: every point, the whole module)")
    margin_mm: float = Field(40.0, gt=0.0, description="reference and scan points within this distance (mm) "
                             "of a selected point or a selected path's segment form the region the fine stage "
                             "registers (bench/results/only_margins.md: accuracy vs margin)")
    min_region_points: int = Field(2000, ge=10, description="fewest model points BCPD++ registers in a focus "
                                   "region, whatever its share of the module (count)")
    region_gamma: float = Field(0.1, gt=0.0, description="BCPD++'s initial-sigma factor in the region (the "
                                "full run's is 10): the region starts from the sparse whole-module fit, so it "
                                "starts sharp, and it has no global rigid part of its own (factor)")
    whole_points: int = Field(2000, ge=10, description="model points of the sparse whole-module pass (BCPD++ "
                              "and both corrections) that places the region along the stack before its fine "
                              "fit (count)")
    whole_correction_points: int = Field(60000, ge=100, description="model points the sparse pass's along-stack "
                                         "and sideways corrections use at most (count; the full run's "
                                         "stack.max_model_points, 60000: 15000 halved the pass's time but a path "
                                         "along a horizontal prismatic stack came out 3.5 mm off instead of 1.7)")


def parse_selection(text: str | None) -> tuple[str, ...] | None:
    """``"weld_01, path:top_seam"`` -> ``("weld_01", "path:top_seam")`` (None passes through).

    Raises
    ------
    InputError
        An empty selection (``--only ""`` or only commas).
    """
    if text is None:
        return None
    names = tuple(dict.fromkeys(s.strip() for s in str(text).split(",") if s.strip()))
    if not names or any(n in (ID_PREFIX, PATH_PREFIX) for n in names):
        raise InputError(None, f"--only needs support point ids and/or path:NAME, comma-separated (got {text!r})")
    return names


@dataclass(frozen=True)
class Selection:
    """A resolved selection.

    Attributes
    ----------
    rows : ndarray (K,) of int     the selected rows of the points file, in file order
    paths : tuple of str           the paths the selection holds whole (their points are in ``rows``)
    """

    rows: np.ndarray
    paths: tuple[str, ...] = field(default_factory=tuple)


def _resolve(points: SupportPoints, names, source) -> Selection:
    from .engagement import path_groups

    index = {pid: i for i, pid in enumerate(points.ids)}
    groups = path_groups(points.paths)
    picked: set[int] = set()
    unknown: list[str] = []
    for name in names:
        if name.startswith(PATH_PREFIX):
            rows = groups.get(name[len(PATH_PREFIX):])
            if rows is None:
                unknown.append(name)
            else:
                picked.update(int(i) for i in rows)
            continue
        pid = name[len(ID_PREFIX):] if name.startswith(ID_PREFIX) else name
        if pid in index:
            picked.add(index[pid])
        else:
            unknown.append(name + (f" (a path: write path:{pid})" if pid in groups else ""))
    if unknown:
        known_paths = ", ".join(f"path:{p}" for p in groups) or "none"
        raise InputError(source, f"--only names no such support point or path: {', '.join(unknown)} "
                         f"(ids are the file's id column; paths here: {known_paths})")
    whole = tuple(p for p, rows in groups.items() if picked.issuperset(int(i) for i in rows))
    return Selection(np.array(sorted(picked), int), whole)


def select_points(points: SupportPoints, names, source=None) -> tuple[SupportPoints, Selection]:
    """The support points a selection names.

    Parameters
    ----------
    points : SupportPoints
        Every point of the points file (reference frame, mm).
    names : sequence of str
        As :func:`parse_selection` gives them.
    source : str or Path, optional
        The points file, named in the error.

    Returns
    -------
    selected : SupportPoints
        The selected rows in file order; a path's name is kept only where the selection holds the
        whole path (elsewhere ``''``: the point is reported alone).
    selection : Selection

    Raises
    ------
    InputError
        Names that are neither an id nor (with ``path:``) a path of the file; one line naming them.
    """
    sel = _resolve(points, names, source)
    r = sel.rows
    paths = None
    if points.paths is not None:
        paths = tuple(points.paths[i] if points.paths[i] in sel.paths else "" for i in r)
    return SupportPoints(tuple(points.ids[i] for i in r), np.asarray(points.xyz, float)[r],
                         None if points.normals is None else np.asarray(points.normals, float)[r], paths), sel


def _distance_to_segments(X: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Distance (n,) of each point of ``X`` (n, 3) to the nearest of the segments ``A[j] -> B[j]`` (mm)."""
    d = np.full(len(X), np.inf)
    for a, b in zip(A, B):
        ab = b - a
        L2 = float(ab @ ab)
        t = np.zeros(len(X)) if L2 == 0 else np.clip((X - a) @ ab / L2, 0.0, 1.0)
        d = np.minimum(d, np.linalg.norm(X - a - t[:, None] * ab, axis=1))
    return d


def path_segments(xyz: np.ndarray, paths) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive support-point pairs of every named path: starts (S, 3) and ends (S, 3)."""
    from .engagement import path_groups

    P = np.asarray(xyz, float)
    pairs = [(i, j) for rows in path_groups(paths).values() for i, j in zip(rows[:-1], rows[1:])]
    if not pairs:
        return np.zeros((0, 3)), np.zeros((0, 3))
    i, j = np.array(pairs).T
    return P[i], P[j]


def near(X: np.ndarray, anchors: np.ndarray, paths, margin_mm: float) -> np.ndarray:
    """Which points of ``X`` (n, 3) lie within ``margin_mm`` of an anchor (K, 3) or of a segment
    between consecutive anchors of one path (``paths``: name per anchor, ``''`` for none). bool (n,)."""

    X = np.asarray(X, float)
    A = np.asarray(anchors, float)
    if len(A) == 0 or len(X) == 0:
        return np.zeros(len(X), bool)
    S0, S1 = path_segments(A, paths)
    # a point within the margin of a segment is within margin + half its length of an end
    reach = margin_mm + (0.5 * float(np.linalg.norm(S1 - S0, axis=1).max()) if len(S0) else 0.0)
    d, _ = kd_query(kd_tree(A), X, 1, reach * (1 + 1e-9))
    if len(S0):
        cand = np.flatnonzero(np.isfinite(d) & (d > margin_mm))
        d[cand] = np.minimum(d[cand], _distance_to_segments(X[cand], S0, S1))
    return d <= margin_mm


@dataclass(frozen=True)
class FocusRegion:
    """The part of the posed reference and of the scan that the fine stage registers.

    Attributes
    ----------
    model : ndarray bool (M,)   posed reference points in the region
    scan : ndarray bool (N,)    scan points in the region
    margin_mm : float
    scale_ratio : float         the full scan's spread over the region's (BCPD's normalisation, ratio)
    """

    model: np.ndarray
    scan: np.ndarray
    margin_mm: float
    scale_ratio: float

    @property
    def model_fraction(self) -> float:
        """Share of the model points in the region (0..1)."""
        return float(self.model.mean()) if len(self.model) else 0.0

    def info(self) -> dict:
        """What the result's ``quality.focus`` records."""
        return {"margin_mm": self.margin_mm, "model_points": int(self.model.sum()),
                "model_points_whole": int(len(self.model)), "scan_points": int(self.scan.sum()),
                "scan_points_whole": int(len(self.scan)), "scale_ratio": self.scale_ratio}


def _spread(P: np.ndarray) -> float:
    """RMS per-coordinate spread about the mean (mm): what BCPD's ``normalize`` divides by."""
    return float(np.sqrt(np.mean((P - P.mean(axis=0)) ** 2))) if len(P) else 1.0


def focus_region(model_cam: np.ndarray, scan: Cloud, anchors_cam: np.ndarray, paths, margin_mm: float,
                 scan_anchors: np.ndarray | None = None) -> FocusRegion:
    """The focus region around the selected points, after the coarse pose.

    Parameters
    ----------
    model_cam : ndarray, shape (M, 3)
        The posed reference (camera frame, mm).
    scan : Cloud
        The merged scan (camera frame, mm), N points.
    anchors_cam : ndarray, shape (K, 3)
        The selected support points under the rigid pose (camera frame, mm).
    paths : sequence of str, length K, or None
        Path name per anchor (``''``: none); consecutive anchors of a path add their segment.
    margin_mm : float
    scan_anchors : ndarray, shape (K, 3), optional
        Where the scan's region is centred (the points' deformed estimates); default
        ``anchors_cam``.

    Returns
    -------
    FocusRegion
    """
    m = near(model_cam, anchors_cam, paths, margin_mm)
    s = near(scan.points, anchors_cam if scan_anchors is None else scan_anchors, paths, margin_mm)
    if m.sum() < 10 or s.sum() < 10:
        raise InputError(None, f"the --only region ({margin_mm:g} mm around the selected points) holds "
                         f"{int(m.sum())} model and {int(s.sum())} scan points: nothing to register finely")
    return FocusRegion(m, s, float(margin_mm), _spread(scan.points) / _spread(scan.points[s]))


def focused_config(cfg, region: FocusRegion):
    """The pipeline configuration the fine stage runs under in ``region``.

    BCPD++'s point budget scales with the region's share of the model (the full run's density,
    at least ``focus.min_region_points``), and its lengths in normalised units (kernel width,
    tolerance, KD-tree switch) are rescaled by ``region.scale_ratio``, so that the kernel is as wide
    in mm as over the whole module. (Rescaling the rigidity ``lmbd`` by the ratio's inverse square
    too, which keeps the whole prior's energy in mm, was measured and is not used: on the twin's
    pouch case it moved the selected points 0.05-0.2 mm farther from truth than the kernel width
    alone; bench/results/only.md.)
    """
    fine, b = cfg.fine, cfg.fine.bcpd
    r = region.scale_ratio
    frac = region.model_fraction
    n = max(cfg.focus.min_region_points, int(round(fine.n_points * frac)))
    n_scan = None if fine.n_scan_points is None else max(cfg.focus.min_region_points,
                                                         int(round(fine.n_scan_points * frac)))
    bcpd = b.model_copy(update={"beta": b.beta * r, "tol": b.tol * r, "kdtree_sigma": b.kdtree_sigma * r,
                                "transform": "none", "gamma": cfg.focus.region_gamma})
    return cfg.model_copy(update={"fine": fine.model_copy(update={"n_points": min(n, fine.n_points),
                                                                  "n_scan_points": n_scan, "bcpd": bcpd})})


@dataclass(frozen=True)
class FocusedFit:
    """The fine stage under ``--only``: a sparse pass over the whole module, then the region.

    A region in the middle of a stack sees a periodic structure (cells, grooves) displaced by
    the swelling of every cell between it and the ends; registered alone it can lock onto the
    wrong cell or lose the accumulated along-stack shift (twin: 9-35 mm off in the middle of a
    horizontal prismatic stack). So the whole module is first fitted at a low density
    (``focus.whole_points``, every step of the full run: BCPD++, along-stack, sideways), which
    fixes the along-stack walk and the whole deformation's rigid part from the ends; the region
    then starts from that field and is fitted at the full run's density.

    Attributes
    ----------
    region : FocusRegion
    base : DeformationFit     the sparse whole-module fit (camera frame, mm)
    config : PipelineConfig   the region's (:func:`focused_config`)
    """

    region: FocusRegion
    base: object
    config: object

    def fit(self, pose, scan: Cloud, scan_tree=None):
        """The deform stage on the region (``pose``: the region's
        :class:`~batloc.registration.decide.PosedReference`; ``scan`` the region's), started from
        the base: the same result as :meth:`PosedReference.fit <batloc.registration.decide.PosedReference.fit>`,
        its ``deform`` the two fields composed."""
        from dataclasses import replace

        from .registration.deform import fit_deformation

        base, c = self.base, self.config
        start = base.deform(np.asarray(pose.ref_cam, float))
        fit = fit_deformation(start, pose.ref_normals_cam, scan, base.points, base.normals, pose.axes_cam,
                              fine=c.fine, stack=c.stack, lateral=c.lateral, scan_tree=scan_tree)
        return replace(fit, deform=lambda X: fit.deform(base.deform(X)))


def start_focus(ref_cam, ref_normals_cam, scan: Cloud, points_rigid, point_normals_cam, stack_axis_cam, paths, cfg,
                scan_tree=None) -> FocusedFit:
    """The focus region of the selected points and the sparse whole-module fit it starts from.

    Parameters
    ----------
    ref_cam, ref_normals_cam : ndarray, shape (M, 3)
        The posed reference and its outward normals (camera frame, mm).
    scan : Cloud
        The whole merged scan (camera frame), N points.
    points_rigid, point_normals_cam : ndarray, shape (K, 3)
        The selected support points under the rigid pose and their CAD normals (camera frame).
    stack_axis_cam : ndarray, shape (3,) or (2, 3)
        The stack axis (and a lattice's second direction), as :func:`~batloc.registration.deform.fit_deformation`.
    paths : sequence of str, length K, or None
        Path name per selected point (whole paths only, :func:`select_points`).
    cfg : PipelineConfig
    scan_tree : cKDTree, optional
        Over ``scan.points``.

    Returns
    -------
    FocusedFit
        Its ``region.model`` / ``region.scan`` masks select what the fine stage then gets.
    """
    from .registration.deform import fit_deformation

    sparse = cfg.model_copy(update={
        "fine": cfg.fine.model_copy(update={"n_points": min(cfg.focus.whole_points, cfg.fine.n_points),
                                            "n_scan_points": None}),
        "stack": cfg.stack.model_copy(update={"max_model_points": min(cfg.focus.whole_correction_points,
                                                                      cfg.stack.max_model_points)})})
    base = fit_deformation(ref_cam, ref_normals_cam, scan, points_rigid, point_normals_cam, stack_axis_cam,
                           fine=sparse.fine, stack=sparse.stack, lateral=sparse.lateral, scan_tree=scan_tree)
    # the model's region around the points as planned (rigid pose), the scan's around where the
    # sparse fit put them: the two crops cut the same piece of the deformed module
    region = focus_region(ref_cam, scan, points_rigid, paths, cfg.focus.margin_mm, scan_anchors=base.points)
    return FocusedFit(region, base, focused_config(cfg, region))


def focus_fine_stage(pose, scan: Cloud, scan_tree, points: SupportPoints, coarse, cfg):
    """The pipeline's hook: what its fine stage works on under ``--only``.

    Parameters
    ----------
    pose : PosedReference
        The reference and the selected support points under the coarse pose (camera frame, mm).
    scan : Cloud
        The whole scan (camera frame), N points; ``scan_tree`` over its points.
    points : SupportPoints
        The selected points (:func:`select_points`).
    coarse : CoarseResult
    cfg : PipelineConfig

    Returns
    -------
    pose, scan, scan_tree, fit_on, info
        The region's posed reference and scan (and a tree over it), the deform stage to run on
        them (``fit_on(pose, scan, scan_tree) -> DeformationFit``) and ``info`` for
        ``quality.focus``. Where the placement is decided on the deformed models (the coarse
        margin is below ``coarse.deformed_check_below`` and a rival is to be decided), that
        decision needs the whole module: everything is returned unchanged, with the whole
        module's deform stage.
    """
    from dataclasses import replace


    def whole(p, s, t):
        return p.fit(s, cfg, t)

    if coarse.needs_deformed_decision(cfg.coarse):
        return pose, scan, scan_tree, whole, {"region": "whole module: the placement is decided on the deformed models"}
    t0 = time.perf_counter()
    foc = start_focus(pose.ref_cam, pose.ref_normals_cam, scan, pose.points_cam, pose.point_normals_cam,
                      pose.axes_cam, points.paths, cfg, scan_tree)
    m = foc.region.model
    cropped = scan.subset(foc.region.scan)
    info = {**foc.region.info(), "whole_pass_s": time.perf_counter() - t0}
    return (replace(pose, ref_cam=pose.ref_cam[m], ref_normals_cam=pose.ref_normals_cam[m]), cropped,
            kd_tree(cropped.points), foc.fit, info)
