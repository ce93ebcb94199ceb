"""Which rigid pose to keep when rivals come close: decided on the deformed models.

:func:`decide_on_deformed` runs after the deform stage under the coarse stage's chosen pose
(:class:`PosedReference`: the reference and the support points under one rigid pose) and fits
the deformation under each close rival too; :func:`batloc.pipeline.localize` keeps the winner.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..transforms import apply, unit
from ..types import Cloud, SupportPoints
from .coarse import ReferenceTrees, explained_fraction, telling_points
from .deform import DeformationFit, fit_deformation

log = logging.getLogger(__name__)

__all__ = ["PosedReference", "decide_on_deformed", "pair_decided", "rival_poses", "telling_pairs"]


@dataclass(frozen=True)
class PosedReference:
    """The reference and the support points under one rigid pose (camera frame, mm).

    Attributes
    ----------
    placement : int
        The resting orientation (index into the model's candidates, or 0 when the up is given).
    T_ref_to_cam : ndarray, shape (4, 4)
        The rigid pose, reference -> camera.
    ref_cam, ref_normals_cam : ndarray, shape (M, 3)
        The reference points seen under that orientation, and their outward normals.
    points_cam, point_normals_cam : ndarray, shape (K, 3)
        The support points and their outward normals, rigidly posed.
    stack_axis_cam : ndarray, shape (3,)
        The model's stack axis.
    lattice_axis_cam : ndarray, shape (3,) or None
        Its lattice's second direction (cells in a holder; None for a stack).
    """

    placement: int
    T_ref_to_cam: np.ndarray
    ref_cam: np.ndarray
    ref_normals_cam: np.ndarray
    points_cam: np.ndarray
    point_normals_cam: np.ndarray
    stack_axis_cam: np.ndarray
    lattice_axis_cam: np.ndarray | None = None

    @classmethod
    def make(cls, model, places, k: int, T_ref_to_cam: np.ndarray, points: SupportPoints,
             point_normals: np.ndarray) -> PosedReference:
        """``point_normals``: the support points' outward normals, reference frame
        (:func:`batloc.pipeline._support_normals`); ``places``: (up, visible mask) per orientation."""
        T_ref_to_cam = np.asarray(T_ref_to_cam, float)
        ref_k = model.subset(places[k][1])
        return cls(k, T_ref_to_cam, apply(T_ref_to_cam, ref_k.points),
                   apply(T_ref_to_cam, ref_k.normals, rotate_only=True), apply(T_ref_to_cam, points.xyz),
                   apply(T_ref_to_cam, point_normals, rotate_only=True),
                   apply(T_ref_to_cam, np.asarray(model.stack_axis, float), rotate_only=True),
                   None if getattr(model, "lattice_axis", None) is None
                   else apply(T_ref_to_cam, np.asarray(model.lattice_axis, float), rotate_only=True))

    @property
    def axes_cam(self) -> np.ndarray:
        """The directions the fine stage's corrections run along: the stack axis, and the
        lattice's second direction where there is one; shape (1, 3) or (2, 3)."""
        return np.array([self.stack_axis_cam] if self.lattice_axis_cam is None
                        else [self.stack_axis_cam, self.lattice_axis_cam], float)

    def reference_up(self, T_obj_to_cam) -> np.ndarray:
        """The reference direction registered onto the table's up axis (or the candidate's)."""
        if T_obj_to_cam is None:
            return np.asarray(self.T_ref_to_cam[:3, :3].T @ np.array([0.0, -1.0, 0.0]))
        return unit(self.T_ref_to_cam[:3, :3].T @ np.asarray(T_obj_to_cam, float)[:3, 2])

    def fit(self, scan: Cloud, cfg, scan_tree=None, init: DeformationFit | None = None, *,
            corrections: bool = True, field: DeformationFit | None = None) -> DeformationFit:
        """The deform stage (:func:`~batloc.registration.deform.fit_deformation`) from this pose
        onto ``scan`` with ``cfg``'s (a ``PipelineConfig``) ``fine``, ``stack`` and ``lateral``;
        from ``init``, an earlier fit under this pose, with ``cfg.warm_start``'s loops and sigma.
        ``corrections=False``: BCPD++ alone, without the along-stack and sideways corrections
        (what :func:`decide_on_deformed` compares: the smooth field). ``field``: such a fit
        under this pose on this very ``scan``; its BCPD++ is kept and only the corrections run
        (the same fit as with ``corrections=True`` from the start)."""
        fine, stack, lateral, factor = cfg.fine, cfg.stack, cfg.lateral, 1.0
        if not corrections:
            stack = stack.model_copy(update={"enabled": False})
            lateral = lateral.model_copy(update={"enabled": False})
        if init is not None:
            w = cfg.warm_start
            fine = fine.model_copy(update={"bcpd": fine.bcpd.model_copy(update={
                "min_iter": w.min_iter, "max_iter": max(w.min_iter, w.max_iter)})})
            stack = stack.model_copy(update={"iterations": min(stack.iterations, w.stack_iterations)})
            factor = w.sigma_factor
        return fit_deformation(self.ref_cam, self.ref_normals_cam, scan, self.points_cam, self.point_normals_cam,
                               self.axes_cam, fine=fine, stack=stack, lateral=lateral,
                               scan_tree=scan_tree, init=init, init_sigma_factor=factor,
                               fine_result=None if field is None else field.fine)


def pair_decided(s_a: float, s_b: float, cfg, n_a: int | None = None, n_b: int | None = None) -> bool:
    """Whether a pose that explains the fraction ``s_a`` of its ``n_a`` telling points beats one
    that explains ``s_b`` of its ``n_b`` (``cfg``: a ``CoarseConfig``; counts not given are not
    checked).

    It does by ``cfg.deformed_min_margin`` or more; or, explaining at least
    ``cfg.deformed_sure_fraction``, by leaving ``cfg.deformed_min_ratio`` times fewer of them
    unexplained, where both poses have ``cfg.deformed_ratio_min_telling`` telling points or more.
    A swollen stack's deformation makes a wrong pose explain most of a large difference set too:
    the twin's prismatic stacks turned end for end explain 0.84-0.88 of 27,000 telling points
    against the right pose's 0.94-0.97 (held-out campaign 7373; 3 times as many unexplained),
    short of a fixed margin of 0.3. On a small difference set the ratio is noise: a prismatic
    module of 11 cells (``batloc simulate --seed 1``) looks the same upside down but for 81 + 115
    telling points, and the wrong pose explained 0.957 of its own against the right one's 0.864:
    11 points against 5 decided it, 235-336 mm off. Fewer than ``cfg.deformed_min_telling`` on
    either pose, or NaN, decide nothing.

    Examples
    --------
    >>> from batloc.registration.coarse import CoarseConfig
    >>> c = CoarseConfig()
    >>> pair_decided(0.957, 0.864, c), pair_decided(0.80, 0.60, c), pair_decided(0.80, 0.45, c)
    (True, False, True)
    >>> pair_decided(0.957, 0.864, c, 115, 81), pair_decided(0.957, 0.864, c, 27000, 26000)
    (False, True)
    """
    if not (np.isfinite(s_a) and np.isfinite(s_b)) or s_a <= s_b:
        return False
    counted = n_a is not None and n_b is not None
    if counted and min(n_a, n_b) < cfg.deformed_min_telling:
        return False
    if s_a - s_b >= cfg.deformed_min_margin:
        return True
    if counted and min(n_a, n_b) < cfg.deformed_ratio_min_telling:
        return False
    return s_a >= cfg.deformed_sure_fraction and (1.0 - s_b) >= cfg.deformed_min_ratio * (1.0 - s_a)


def _same_answers(cands, lead, beats, cfg) -> None:
    """Rivals whose deformed support points agree are one answer (``cfg.same_answer_mm``, every
    point; BCPD++'s fields, as the check compares them): the pair between them decides nothing
    (``lead`` and ``beats`` updated in place: neither caps the other, each beats the other), and a
    pose that beats one of them beats the other too. A rival slid along the stack from another
    (a swollen stack fits rigidly against either end) explains about as much of the telling
    points as the chosen pose where the two differ by the slide: held-out campaign 4848, case 102
    (a prismatic stack lying on its side, turned end for end, 204 mm off) 0.862 of 17,083
    against the right pose's 0.902, while the same rival unslid explained 0.025 of 981; the two
    rivals' fields put the support points 1.23 mm (median), 2.03 mm (max) apart, other answers
    150-280 mm."""
    n = len(cands)
    if n < 3:
        return
    answers = [np.asarray(f.fine.deformation.transform(q.points_cam)) for _, q, f in cands[1:]]
    same = np.zeros((n, n), bool)
    for i in range(1, n):
        for j in range(i + 1, n):
            d = np.linalg.norm(answers[i - 1] - answers[j - 1], axis=1)
            log.info("deformed check: %s and %s put the support points %.2f mm (median), %.2f mm (max) apart",
                     cands[i][0], cands[j][0], float(np.median(d)), float(d.max()))
            same[i, j] = same[j, i] = bool(len(d)) and bool(np.all(d <= cfg.same_answer_mm))
    if not same.any():
        return
    for i, j in zip(*np.nonzero(same)):
        beats[i, j] = True
        lead[i, j] = np.inf
    for w in range(n):  # through one shared answer: beating a rival beats its equals
        for i, j in zip(*np.nonzero(same)):
            if w not in (i, j) and beats[w, i] and not beats[w, j]:
                beats[w, j], lead[w, j] = True, lead[w, i]


def rival_poses(coarse, model, places, points: SupportPoints, point_normals: np.ndarray,
                cfg) -> list[tuple[str, PosedReference]]:
    """The close rivals :func:`decide_on_deformed` fits and compares, posed: ``(name, pose)``
    each, closest first (``coarse.deformed_check_rivals(cfg.coarse)``); the arguments are
    :func:`decide_on_deformed`'s. A caller may fit them itself (all at once: the fits are
    independent of each other and of the chosen pose's) and hand them over as ``rivals=``."""
    return [(r.name, PosedReference.make(model, places, r.placement, r.transform, points, point_normals))
            for r in coarse.deformed_check_rivals(cfg.coarse)]


def telling_pairs(poses: list[PosedReference], model, places, cfg) -> dict[tuple[int, int], tuple]:
    """The telling points of every pair of ``poses`` (the chosen pose first, then
    :func:`rival_poses`' in order): ``{(i, j): (Da, Db)}`` for ``i < j``, reference frame
    (:func:`~batloc.registration.coarse.telling_points` on the reference thinned to at most about
    60,000 points, differences of ``cfg.coarse.deformed_telling_mm``; a
    :class:`~batloc.reference.ReferenceModel` keeps those points' trees, ``memo``). Rigid
    poses only: a caller may make them while the deformations are being fitted."""
    c = cfg.coarse

    def thinned():
        sub = max(1, len(model) // 60000)
        ref = np.asarray(model.points)[::sub]
        return sub, ref, ReferenceTrees.of(ref)  # the same points for every pair: built once

    # a ReferenceModel keeps them: built once per model, not per job
    sub, ref, ref_trees = model.memo("telling_trees", thinned) if hasattr(model, "memo") else thinned()
    out = {}
    for i in range(len(poses)):
        for j in range(i + 1, len(poses)):
            pi, pj = poses[i], poses[j]
            out[(i, j)] = telling_points(ref, places[pi.placement][1][::sub], places[pj.placement][1][::sub],
                                         np.linalg.inv(pi.T_ref_to_cam) @ pj.T_ref_to_cam, c,
                                         c.deformed_telling_mm, ref_trees=ref_trees)
    return out


def decide_on_deformed(pose: PosedReference, fit: DeformationFit, coarse, model, places, points: SupportPoints,
                       point_normals: np.ndarray, cloud: Cloud, scan_tree, cfg, fit_pose=None, rivals=None,
                       telling=None, agreed: frozenset = frozenset()):
    """Decide between the chosen rigid pose and its close rivals on the deformed models: the rigid
    fitness cannot, since a swollen stack misplaces the telling features of every rigid pose by
    millimetres, and those features are a small share of the surface.

    The deformation is fitted under each rival in another resting orientation (upside down, end
    for end) whose coarse margin is below ``coarse.deformed_check_below`` (at most
    ``coarse.max_deformed_rivals`` of them), and every two poses are compared where they differ
    (:func:`~batloc.registration.coarse.asymmetry_scores`, differences of at least
    ``coarse.deformed_telling_mm``): a pose wins a pair when it explains clearly more of its own
    telling points (:func:`pair_decided`). The pose that wins every pair is kept, with the
    smallest of its leads as its margin; when none does (a module that looks the same turned
    over: no telling points, or fractions within noise) the result is ambiguous (margin 0). On a
    module with telling features the right pose explains nearly all of its own and a wrong one
    few (measured 0.5-1.0 apart on the twin's variants), or, where the difference is most of the
    module, a few times fewer left unexplained.

    ``fit_pose`` (callable, ``PosedReference -> DeformationFit``) fits each rival; by default
    BCPD++ alone (``PosedReference.fit(..., corrections=False)``) on ``cloud``: the comparison
    uses nothing else. A caller that keeps fixtures in contact out of the fit
    (:func:`batloc.pipeline.localize`) passes its own, and ``fit`` is then the chosen pose's
    fit made that way: a jaw pulling one pose's fit by millimetres blurs its telling features.
    When a rival wins, the fit returned is the one ``fit_pose`` made: without the corrections
    (``PosedReference.fit(..., field=)`` adds them). ``rivals`` (a list of ``(name, pose, fit)``:
    the poses of :func:`rival_poses`, in its order, each fitted as ``fit_pose`` would): fits made
    already, used instead of ``fit_pose``. ``telling``: :func:`telling_pairs` of the chosen pose
    and those rivals, made already (it needs the rigid poses alone). ``agreed``: names of rivals
    that are not rivals at all: slides of the chosen pose along the stack whose fit came out as
    the chosen pose's (:meth:`~batloc.registration.coarse.CoarseResult.slide_rivals`; the
    caller fits and compares them); they neither cap the margin nor count as the closest rival.

    Rivals on the chosen resting face (turned about the up axis) that are not fitted here keep
    the coarse stage's fitness margin, which caps the result's, unless
    ``coarse.deformed_rivals == "all"``. With ``"turned"`` (the default) those turned by at
    least ``coarse.deformed_min_turn_deg`` (end for end) are decided here: the fitness can prefer
    a horizontal stack end for end by a margin of 0.06-0.12 (two held-out campaign cases,
    180-300 mm off), and the deformed models then tell the ends apart by 0.6-0.8. Until the
    seventh session their fitness margin capped the result's too, and so refused 25 of 27
    horizontal stacks of held-out campaign 7373 that the deformed models decided by 0.6-0.9.
    The cap hid an accuracy problem: without it modules were accepted with ``ok`` points up to
    2.8 mm off (horizontal prismatic stacks in jaws: their side faces' height is not pinned by
    the scan), which their sigma now carries (:func:`batloc.quality.vertical_gap`).

    The comparison uses BCPD++'s smooth field only: it follows the stack's swelling (so the
    telling features of the right pose line up) but cannot make the millimetre steps a wrong
    pose needs (the along-stack step could: it shifts each cross-section on its own).

    Returns
    -------
    margin : float
    pose : PosedReference
    fit : DeformationFit
    winner : str
        ``"chosen"``, or the name of the rival that won (``pose``/``fit`` are then its).
    """
    c = cfg.coarse
    every = c.deformed_rivals == "all"
    close = coarse.deformed_check_rivals(c)
    if not close:
        margin = float(coarse.flip_margin) if not agreed else \
            min((r.margin for r in coarse.rivals if r.name not in agreed), default=1.0)
        return margin, pose, fit, "chosen"
    # unless told otherwise, rivals in the chosen orientation (a turn about the up axis) keep the
    # coarse stage's margin as a cap: the deformed check may pick the other of the two or refuse,
    # never accept what the fitness margin alone would refuse
    fitted = {r.name for r in close}
    same = 1.0 if every else min((r.margin for r in coarse.rivals if r.placement == pose.placement
                                  and r.name not in fitted and r.name not in agreed), default=1.0)
    cands = [("chosen", pose, fit)]
    if rivals is not None:
        if [name for name, _, _ in rivals] != [r.name for r in close]:
            raise ValueError("decide_on_deformed: rivals= must be rival_poses()'s, in its order")
        cands += list(rivals)
    else:
        for name, p in rival_poses(coarse, model, places, points, point_normals, cfg):
            cands.append((name, p, p.fit(cloud, cfg, scan_tree, corrections=False) if fit_pose is None
                          else fit_pose(p)))
    if telling is None:
        telling = telling_pairs([q for _, q, _ in cands], model, places, cfg)
    n = len(cands)
    lead = np.full((n, n), np.inf)  # lead[i, j]: how much more of its telling points i explains than j
    beats = np.eye(n, dtype=bool)   # beats[i, j]: i wins the pair (pair_decided)
    for i in range(n):
        for j in range(i + 1, n):
            (_, pi, fi), (_, pj, fj) = cands[i], cands[j]
            Da, Db = telling[(i, j)]
            si, sj = (explained_fraction(D, lambda P, f=f, q=q: f.fine.deformation.transform(apply(q.T_ref_to_cam, P)),
                                         cloud.points, cloud.normals, scan_tree, c)
                      for D, f, q in ((Da, fi, pi), (Db, fj, pj)))
            log.info("deformed check: %s %.3f vs %s %.3f (%d + %d telling points)", cands[i][0], si, cands[j][0], sj,
                     len(Da), len(Db))
            d = si - sj if np.isfinite(si) and np.isfinite(sj) else 0.0
            lead[i, j], lead[j, i] = d, -d
            beats[i, j] = pair_decided(si, sj, c, len(Da), len(Db))
            beats[j, i] = pair_decided(sj, si, c, len(Db), len(Da))
    _same_answers(cands, lead, beats, c)
    winners = np.flatnonzero(beats.all(axis=1))
    if not len(winners):
        return 0.0, pose, fit, "chosen"
    w = int(winners[0])  # at most one: two poses cannot each beat the other
    name, p, f = cands[w]
    return float(min(lead[w].min(), same)), p, f, name
