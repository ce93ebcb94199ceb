"""Along-stack refinement: the fine stage's last step.

Cells breathe along the stack: each cell's thickness changes on its own, so the displacement
along the stack axis is a rough function of the stack coordinate (a random walk over the cells)
while everything across the stack moves slowly. A smooth BCPD field (the prior must be stiff,
or large flat faces slide) fits that walk with a near-linear stretch and leaves errors of
several mm in the middle of a prismatic stack, where a housing hides the cells and only the
terminals, busbar ends and cell grooves show where each cell sits (twin cases in
bench/results/fault_campaign.md before this step: 37 of 167 good cases had a point > 2 mm off).

This step fits that walk directly. Every cross-section of the module (a slab of the deformed
reference at stack coordinate ``s``) gets one extra shift ``delta(s)`` along the axis, a
piecewise-linear function on knots every ``knot_spacing_mm``. Point-to-plane ICP on the axis
direction only: with correspondences ``(p_i, q_i, n_i)`` (model point, scan point, scan normal)
the residual ``n_i . (q_i - p_i - delta(s_i) a)`` is linear in the knot values, so each loop
solves the regularised normal equations::

    (J^T W J / sigma_n^2 + D^T D / sigma_c^2 + I / sigma_p^2) delta = J^T W r / sigma_n^2

with ``J_i = (n_i . a) * hat(s_i)`` (hat: the knots' interpolation weights), ``D`` the second
difference (kinks allowed between cells), and the prior ``sigma_p`` on the BCPD estimate. Faces
whose normal is across the axis carry no information and drop out by ``(n_i . a)^2``; where a
whole stretch of the stack has none, ``delta`` is interpolated and its posterior standard
deviation (the diagonal of the inverse) grows, which the reported uncertainty adds. The
correspondences' scatter about the fitted shift, pooled per knot (``query_misfit``), says where a
section does not move as one; it is the term of the reported uncertainty that best predicts the
large errors.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
from numba import njit
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from .._threads import kd_query, kd_tree
from ..transforms import unit

__all__ = ["StackConfig", "StackResult", "refine_along_stack"]

log = logging.getLogger(__name__)


class StackConfig(BaseModel):
    """Settings of the along-stack refinement (mm).

    Each field's meaning and unit is its ``Field(description=...)``. Knot spacing, curvature
    and Huber scale were chosen on 30 cached fault-campaign cases (draw seed 2026; median worst
    point 1.12 mm against 1.75 without the step); the held-out campaign
    (bench/results/fault_campaign_heldout.md) checks them on cases not used for the choice.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = Field(True, description="refine the non-rigid fit along the stack axis")
    knot_spacing_mm: float = Field(5.0, gt=0.0, description="spacing of the shift's knots along the stack (mm)")
    max_distance_mm: float = Field(4.0, gt=0.0, description="correspondences farther apart are ignored (mm)")
    neighbours: int = Field(8, ge=1, description="scan neighbours searched for one whose normal agrees (count)")
    min_normal_agreement: float = Field(0.8, ge=0.0, le=1.0, description="n_model . n_scan at least (cosine)")
    signed_normals: bool = Field(True, description="normals are oriented (the reference's outward, the "
                                 "scan's toward the camera): a cell's top face never matches the next "
                                 "cell's bottom face across a groove. False: sign free")
    min_axis_normal: float = Field(0.25, ge=0.0, le=1.0, description="|n . axis| at least (cosine): faces "
                                   "across the axis say nothing about it")
    huber_mm: float = Field(0.2, gt=0.0, description="residuals beyond this are down-weighted (mm)")
    noise_mm: float = Field(0.3, gt=0.0, description="sigma_n: residual scale of one correspondence (mm)")
    curvature_mm: float = Field(0.05, gt=0.0, description="sigma_c: allowed second difference per knot (mm)")
    lattice_curvature_mm: float = Field(0.005, gt=0.0, description="sigma_c along a lattice's second direction "
                                        "(cells in a holder, which does not breathe across its rows): the "
                                        "shift stays near linear where no face shows it (mm)")
    lattice_info_cap: float = Field(9.0, gt=0.0, description="info_cap along a lattice's second direction, "
                                    "in the solve too (``cap_in_solve``): a knot's faces fix its shift to "
                                    "noise_mm / sqrt(cap), 0.1 mm, no better (count)")
    prior_mm: float = Field(4.0, gt=0.0, description="sigma_p: prior on the shift, the BCPD estimate's error (mm)")
    info_cap: float = Field(50.0, gt=0.0, description="correspondences are not independent: at most this "
                            "many count per knot in the posterior (count)")
    cap_in_solve: bool = Field(False, description="the info cap weighs the solve too, not only the "
                               "posterior: evidence at a knot cannot outweigh the priors beyond it")
    misfit_window: int = Field(2, ge=0, description="knots each side pooled for the misfit (count)")
    misfit_leverage: float = Field(0.1, ge=0.0, description="weight of the distance (in the section, over "
                                   "the data's RMS spread: a ratio) from the faces that fixed the shift (0: none)")
    iterations: int = Field(8, ge=1, description="match-and-solve rounds at most; stops sooner once no knot "
                            "moves 0.01 mm (count)")
    max_model_points: int = Field(60000, ge=100, description="model points used, a random subset above (count)")
    seed: int = Field(0, description="seed of the random model-point subset")

    def for_lattice(self) -> StackConfig:
        """The settings of the same step along a lattice's second direction: the holder does not
        breathe across its rows, so the shift is stiff (``lattice_curvature_mm``), and a knot's
        faces count as ``lattice_info_cap`` correspondences at most, in the solve as in the
        posterior. With the stack's settings the shift between the two ends' faces followed the
        ends' slopes: 2.2 mm in the middle of a horizontal holder whose faces there the camera
        did not see, sigma 0.35 mm (held-out campaign 4711, case 230)."""
        return self.model_copy(update={"curvature_mm": self.lattice_curvature_mm,
                                       "info_cap": self.lattice_info_cap, "cap_in_solve": True})


@dataclass(frozen=True)
class StackResult:
    """Result of :func:`refine_along_stack` (camera frame, mm).

    Attributes
    ----------
    query_shift : ndarray (K,)     shift along the axis of each query point
    query_std : ndarray (K,)       its posterior standard deviation
    knots_s : ndarray (B,)         knot positions (stack coordinate, mm)
    shift : ndarray (B,)           the shift at the knots
    shift_std : ndarray (B,)
    axis : ndarray (3,)            unit stack axis, camera frame
    n_correspondences : int        used in the last loop
    query_misfit : ndarray (K,)    how far, along the axis, the faces of the query's cross-section
                                   still scatter about the fitted shift (a weighted RMS, mm): a
                                   section that does not move as one, so a point of it may not
                                   follow the shift
    n_iter : int
    seconds : float
    """

    query_shift: np.ndarray
    query_std: np.ndarray
    knots_s: np.ndarray
    shift: np.ndarray
    shift_std: np.ndarray
    axis: np.ndarray
    n_correspondences: int
    n_iter: int
    seconds: float
    query_misfit: np.ndarray | None = None

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Shift camera-frame points (K, 3) by the fitted ``delta(s)`` along the axis."""
        P = np.asarray(points, float)
        return P + np.interp(P @ self.axis, self.knots_s, self.shift)[:, None] * self.axis


def _hat(s: np.ndarray, s0: float, h: float, B: int) -> tuple[np.ndarray, np.ndarray]:
    """Left knot index and weight of the right knot for linear interpolation."""
    u = np.clip((s - s0) / h, 0.0, B - 1 - 1e-9)
    k = np.floor(u).astype(np.int64)
    return k, u - k


@njit(cache=True, nogil=True)
def _agreement(Xn, Pn, jj, rows, signed, thr):  # pragma: no cover (compiled)
    """``(Xn[jj[i, c]] . Pn[rows[i]]) >= thr`` (absolute value unless ``signed``), (n, k) bools,
    without the (n, k, 3) gathers of the NumPy form (a fifth of the along-stack step's time)."""
    n, k = jj.shape
    out = np.zeros((n, k), np.bool_)
    for i in range(n):
        r = rows[i]
        for c in range(k):
            j = jj[i, c]
            a = Xn[j, 0] * Pn[r, 0] + Xn[j, 1] * Pn[r, 1] + Xn[j, 2] * Pn[r, 2]
            out[i, c] = (a if signed else abs(a)) >= thr
    return out


def _match(tree: cKDTree, cur: np.ndarray, Pn: np.ndarray, Xn: np.ndarray, cfg: StackConfig):
    """For each model point the nearest of its ``neighbours`` scan points within
    ``max_distance_mm`` whose normal agrees; returns (model rows, scan rows)."""
    if len(cur) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)

    def agrees(jj, rows):
        ok = _agreement(Xn, Pn, np.ascontiguousarray(jj, np.int64).reshape(len(rows), -1),
                        np.ascontiguousarray(rows, np.int64), bool(cfg.signed_normals), float(cfg.min_normal_agreement))
        return ok.reshape(jj.shape)

    # the nearest scan point first (a k=1 query is several times cheaper): where it is in range
    # and agrees, it is the answer; the k-neighbour search runs only for the other points
    d1, j1 = kd_query(tree, cur, 1, cfg.max_distance_mm)
    found1 = np.isfinite(d1)
    all_rows = np.arange(len(cur))
    ok1 = np.zeros(len(cur), bool)
    ok1[found1] = agrees(j1[found1], all_rows[found1])
    # without any scan point in range, no neighbour is: only the found ones that disagree remain
    rest = np.flatnonzero(found1 & ~ok1)
    if cfg.neighbours > 1 and len(rest):
        d, j = kd_query(tree, cur[rest], cfg.neighbours, cfg.max_distance_mm)
        d, j = d.reshape(len(rest), -1), j.reshape(len(rest), -1)
        found = np.isfinite(d)
        jc = np.where(found, j, 0)
        good = found & agrees(jc, rest)
        first = np.argmax(good, axis=1)               # neighbours come sorted by distance
        hit = good[np.arange(len(rest)), first]
        rows_k, cols_k = rest[hit], jc[hit, first[hit]]
    else:
        rows_k, cols_k = np.zeros(0, np.int64), np.zeros(0, np.int64)
    rows1 = np.flatnonzero(ok1)
    rows = np.concatenate([rows1, rows_k])
    cols = np.concatenate([j1[rows1], cols_k])
    order = np.argsort(rows, kind="stable")
    return rows[order], cols[order].astype(np.int64)


def _normal_equations(k, f, gi, ri, wi, B):
    A = np.zeros((B, B))
    b = np.zeros(B)
    w0, w1 = (1.0 - f) * gi, f * gi
    np.add.at(A, (k, k), wi * w0 * w0)
    np.add.at(A, (k + 1, k + 1), wi * w1 * w1)
    np.add.at(A, (k, k + 1), wi * w0 * w1)
    np.add.at(A, (k + 1, k), wi * w0 * w1)
    np.add.at(b, k, wi * w0 * ri)
    np.add.at(b, k + 1, wi * w1 * ri)
    return A, b


def _misfit(last, P, a, knots, delta, kp, fp, B, cfg):
    """Per knot, pooled over +-``misfit_window`` knots: the weighted mean square of the
    correspondences' axial misfit after the fit (mm^2), and the weighted centre (B, 3) and mean
    square spread (B,) of their in-section positions. Knots without correspondences take the
    values of the nearest knots with some (interpolated); all zero without any."""
    if last is None:
        return np.zeros(B), np.zeros((B, 3)), np.ones(B)
    sel, g, r_full, wi = last
    Ps = P[sel]
    e = (r_full - g * np.interp(Ps @ a, knots, delta)) / g
    w = wi * g * g
    c = Ps - np.outer(Ps @ a, a)                         # in-section position
    win = np.ones(2 * cfg.misfit_window + 1)
    sums = np.zeros((6, B))                              # w, w e^2, w c (3), w |c|^2
    vals = (np.ones_like(e), e * e, c[:, 0], c[:, 1], c[:, 2], np.einsum("ij,ij->i", c, c))
    for kk, ww in ((kp[sel], 1 - fp[sel]), (kp[sel] + 1, fp[sel])):
        for j, v in enumerate(vals):
            np.add.at(sums[j], kk, w * ww * v)
    w0 = cfg.misfit_window  # "full" then centred: "same" would return the window's length when B is shorter
    sums = np.array([np.convolve(row, win)[w0:w0 + B] for row in sums])
    den = sums[0]
    have = den > 0
    if not have.any():
        return np.zeros(B), np.zeros((B, 3)), np.ones(B)
    idx = np.arange(B)
    fill = lambda v: np.interp(idx, idx[have], v[have])  # noqa: E731
    ms = fill(sums[1] / np.maximum(den, 1e-300))
    centre = np.stack([fill(sums[2 + j] / np.maximum(den, 1e-300)) for j in range(3)], axis=1)
    spread = fill(sums[5] / np.maximum(den, 1e-300)) - np.einsum("ij,ij->i", centre, centre)
    return ms, centre, np.maximum(spread, 1.0)


def refine_along_stack(model, model_normals, scan, scan_normals, axis, query,
                       config: StackConfig | None = None, scan_tree: cKDTree | None = None,
                       init: StackResult | None = None) -> StackResult:
    """Fit the per-cross-section shift along the stack axis that best aligns model and scan.

    Parameters
    ----------
    model : array_like, shape (M, 3)
        The deformed reference (after BCPD), camera frame, mm.
    model_normals : array_like, shape (M, 3)
        Its normals, outward (sign free with ``config.signed_normals=False``).
    scan, scan_normals : array_like, shape (N, 3)
        The scan and its normals, toward the camera (so outward too).
    axis : array_like, shape (3,)
        The stack axis, camera frame.
    query : array_like, shape (K, 3)
        Points (the support points after BCPD) whose shift and its uncertainty are wanted.
    config : StackConfig, optional
    scan_tree : scipy.spatial.cKDTree, optional
        A tree over ``scan`` already built.
    init : StackResult, optional
        An earlier fit of the same model (e.g. on fewer views): the loop starts from its shift
        (interpolated onto this fit's knots) instead of zero, so it stops after fewer rounds.

    Returns
    -------
    StackResult
    """
    cfg = config or StackConfig()
    t0 = time.perf_counter()
    a = unit(axis)
    P = np.asarray(model, float)
    Pn = np.asarray(model_normals, float)
    rng = np.random.default_rng(cfg.seed)
    if len(P) > cfg.max_model_points:
        keep = np.sort(rng.choice(len(P), cfg.max_model_points, replace=False))
        P, Pn = P[keep], Pn[keep]
    Pn = unit(Pn)
    X = np.asarray(scan, float)
    Xn = unit(scan_normals)
    Qp = np.asarray(query, float).reshape(-1, 3)
    tree = scan_tree if scan_tree is not None else kd_tree(X)

    # only model points whose normal has a component along the axis can say anything
    useful = np.abs(Pn @ a) >= cfg.min_axis_normal
    P, Pn = P[useful], Pn[useful]
    s_all = np.r_[P @ a, Qp @ a]
    h = cfg.knot_spacing_mm
    s0 = float(s_all.min()) - h if len(s_all) else 0.0
    B = int(np.ceil((float(s_all.max()) + h - s0) / h)) + 1 if len(s_all) else 2
    knots = s0 + h * np.arange(B)
    kp, fp = _hat(P @ a, s0, h, B)
    Dm = np.zeros((B - 2, B))
    idx = np.arange(B - 2)
    Dm[idx, idx], Dm[idx, idx + 1], Dm[idx, idx + 2] = 1.0, -2.0, 1.0
    R = Dm.T @ Dm / cfg.curvature_mm ** 2 + np.eye(B) / cfg.prior_mm ** 2
    delta = np.zeros(B) if init is None else np.interp(knots, init.knots_s, init.shift)
    A_data = np.zeros((B, B))
    n_corr, it = 0, 0
    last = None
    for it in range(1, cfg.iterations + 1):  # noqa: B007 (the count is reported)
        cur = P + np.interp(P @ a, knots, delta)[:, None] * a
        sel, jsel = _match(tree, cur, Pn, Xn, cfg)
        n = Xn[jsel]
        g = n @ a
        ok3 = np.abs(g) >= cfg.min_axis_normal
        sel, jsel, n, g = sel[ok3], jsel[ok3], n[ok3], g[ok3]
        n_corr = len(sel)
        if n_corr == 0:
            break
        q = X[jsel]
        r_full = np.einsum("ij,ij->i", n, q - P[sel])          # residual at delta = 0
        r_now = r_full - g * np.interp(P[sel] @ a, knots, delta)
        wi = np.minimum(1.0, cfg.huber_mm / np.maximum(np.abs(r_now), 1e-12))
        if cfg.cap_in_solve:
            # each knot's correspondences count as at most ``info_cap`` in the solve too: a
            # face's systematic error does not average out over its points
            dsum = np.zeros(B)
            np.add.at(dsum, kp[sel], wi * ((1 - fp[sel]) * g) ** 2)
            np.add.at(dsum, kp[sel] + 1, wi * (fp[sel] * g) ** 2)
            kn = kp[sel] + (fp[sel] > 0.5)
            wi = wi * np.minimum(1.0, cfg.info_cap / np.maximum(dsum[kn], 1e-300))
        A_data, b = _normal_equations(kp[sel], fp[sel], g, r_full, wi, B)
        new = np.linalg.solve(A_data / cfg.noise_mm ** 2 + R, b / cfg.noise_mm ** 2)
        last = (sel, g, r_full, wi)
        step = float(np.max(np.abs(new - delta)))
        delta = new
        if step < 0.01:
            break
    # posterior: correspondences on one face are not independent, so cap each knot's count
    diag = np.diag(A_data).copy()
    scale = np.ones(B)
    cap = cfg.info_cap
    big = diag > cap
    scale[big] = np.sqrt(cap / diag[big])
    A_post = A_data * np.outer(scale, scale)
    C = np.linalg.inv(A_post / cfg.noise_mm ** 2 + R)
    std = np.sqrt(np.maximum(np.diag(C), 0.0))
    kq, fq = _hat(Qp @ a, s0, h, B)
    ms, centre, spread = _misfit(last, P, a, knots, delta, kp, fp, B, cfg)
    lerp = lambda v: (1 - fq) * v[kq] + fq * v[kq + 1]  # noqa: E731
    cq = Qp - np.outer(Qp @ a, a)
    dc = cq - ((1 - fq)[:, None] * centre[kq] + fq[:, None] * centre[kq + 1])
    # a point far (in its section) from the faces that fixed the shift extrapolates it: like a
    # regression's prediction variance, the misfit grows with the distance from the data's centre
    leverage = 1.0 + cfg.misfit_leverage * np.einsum("ij,ij->i", dc, dc) / lerp(spread)
    q_misfit = np.sqrt(lerp(ms) * leverage)
    q_shift = lerp(delta)
    q_var = ((1 - fq) ** 2 * C[kq, kq] + fq ** 2 * C[kq + 1, kq + 1]
             + 2 * fq * (1 - fq) * C[kq, kq + 1])
    secs = time.perf_counter() - t0
    log.info("stack refinement: %d knots, %d correspondences, %d loops, |shift| <= %.2f mm, %.2f s",
             B, n_corr, it, float(np.max(np.abs(delta))) if B else 0.0, secs)
    return StackResult(q_shift, np.sqrt(np.maximum(q_var, 0.0)), knots, delta, std, a, n_corr, it, secs,
                       q_misfit)
