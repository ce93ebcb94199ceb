"""Bayesian Coherent Point Drift (BCPD) and BCPD++ — our own implementation.

References: O. Hirose, "A Bayesian Formulation of Coherent Point Drift", IEEE TPAMI 43(7),
2021; O. Hirose, "Acceleration of Non-Rigid Point Set Registration With Downsampling and
Gaussian Process Regression", IEEE TPAMI 43(8), 2021.

The source ``Y`` (M, D) is moved onto the target ``X`` (N, D) by
``y_m -> s R (y_m + v_m) + t``: a similarity transform plus a non-rigid displacement ``v`` with
a motion-coherence Gaussian-process prior ``v ~ GP(0, k / lambda)``. Variational Bayes
alternates (1) the matching probabilities P, (2) the posterior of ``v`` (mean and
covariance), (3) ``s, R, t`` and (4) the noise variance ``sigma^2``.

Behaviour follows the reference C program (``ohirose/bcpd``) where it matters for matching
its output: normalisation (``-u e|x|y|n``), initial ``sigma = gamma * sqrt(mean pair sq.
distance / D)``, posterior-covariance terms left out of the updates unless
``use_covariance`` (its ``-a``), stopping rule (at least ``min_iter`` loops, then stop when
sigma < tol or the change of sigma < tol), outlier density ``1 / volume(target bounding box)``.

How G is handled: the kernel matrix is always represented as ``Q diag(lam) Q^T`` (exact
eigendecomposition truncated at numerical noise, or Nystrom with ``nystrom_g`` samples); the
displacement update is then an r x r solve, ``O(M r^2)`` per loop (by conjugate gradients for
a high rank, or in the equivalent M x M form where that is cheaper: ``_GSolver``), and the same
basis gives the posterior variance of every displacement and the GP interpolation of BCPD++. Nothing of
size M x N x D or more is ever built; P is reduced block by block (dense), over k nearest
neighbours (``kdtree`` once sigma is small) or through ``nystrom_p`` landmarks.
"""
from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator

from .._threads import map_ranges, n_workers
from ..errors import InputError
from ..transforms import unit
from ._downsample import downsample_indices, parse_downsample
from ._estep import EStats, estep_dense, estep_kdtree, estep_nystrom, knn
from ._gp import DisplacementField, interpolate, posterior_var_from_features
from ._nystrom import NUMPY_LINALG_MAX, exact_basis, nystrom_basis

log = logging.getLogger(__name__)

__all__ = ["BCPDConfig", "BCPDResult", "BCPDInit", "bcpd"]

#: the M x r x r Gram matrix of the displacement update is split over threads from
#: M r^2 / GRAM_WORK_PER_ENTRY >= ``batloc._threads.MIN_PARALLEL_WORK`` (about M r^2 >= 2e7)
GRAM_WORK_PER_ENTRY = 200
#: from this rank of G on, the displacement update is solved by preconditioned CG (see _GSolver)
PCG_MIN_RANK = 400
PCG_TOL = 1e-12
PCG_MAX_ITER = 40
PCG_REFRESH = 10


class BCPDConfig(BaseModel):
    """BCPD / BCPD++ parameters; the reference program's flag in brackets.

    Lengths (``beta``, ``tol``, ``kdtree_sigma``, the downsampling voxel) are in normalised
    units, as in the reference program.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    omega: float = Field(0.0, ge=0.0, lt=1.0, description="outlier probability (fraction) [-w]")
    lmbd: float = Field(2.0, gt=0.0, description="lambda: deformation rigidity (dimensionless) [-l]")
    beta: float = Field(2.0, gt=0.0, description="kernel width (normalised units) [-b]")
    gamma: float = Field(1.0, gt=0.0, description="scales the initial sigma (factor) [-g]")
    kappa: float = Field(1e20, gt=0.0, description="Dirichlet mixing-coefficient randomness (dimensionless; "
                         "1e20: equal mixing) [-k]")
    tol: float = Field(1e-4, gt=0.0, description="convergence tolerance on sigma (normalised units) [-c]")
    max_iter: int = Field(500, ge=1, description="maximum loops (count) [-n]")
    min_iter: int = Field(30, ge=0, description="minimum loops (count) [-N]")
    kernel: Literal["gauss", "imq", "rq"] = Field("gauss", description="kernel [-G]")
    normalize: Literal["e", "x", "y", "n"] = Field(
        "e", description="e: each set by its own stats; x/y: both by the target's/source's; n: none [-u]")
    nystrom_g: int | None = Field(None, ge=2, description="Nystrom samples for G (count; None: dense or "
                                  "automatic) [-K]")
    nystrom_p: int | None = Field(None, ge=2, description="Nystrom samples for P (count; None: dense or "
                                  "automatic) [-J]")
    kdtree: bool = Field(False, description="KD-tree E-step once sigma < kdtree_sigma [-p]")
    downsample: str | None = Field(None, description="BCPD++ downsampling 'B,5000,0.02' (X|Y|B, count, voxel "
                                   "in normalised units) [-D]")
    seed: int = Field(0, description="random seed for Nystrom and downsampling [-r]")
    # ---- beyond the reference's flags
    transform: Literal["similarity", "rigid", "none"] = Field(
        "similarity", description="global part: s,R,t (reference); R,t with s=1 in data units; none")
    use_covariance: bool = Field(False, description="posterior covariance in the updates [-a]")
    normal_tau: float = Field(
        0.2, gt=0.0, description="with normals given: matching weight exp((|n_x . n_y| - 1) / tau) (dimensionless)")
    kdtree_sigma: float = Field(0.20, gt=0.0, description="sigma below which the KD-tree takes over (normalised "
                                "units) [-f]")
    kdtree_k: int = Field(40, ge=1, description="neighbours per target point in the KD-tree E-step (count)")
    kdtree_radius: float = Field(7.0, gt=0.0, description="KD-tree search radius (in units of sigma) [-d]")
    kdtree_stall: int = Field(
        10, ge=1, description="with kdtree and nystrom_p: switch to the KD-tree once sigma (< 0.5) has "
        "not improved by 1 % in this many Nystrom loops (count; the Nystrom E-step cannot resolve small sigma)")
    kdtree_reuse: int = Field(
        8, ge=1, description="reuse KD-tree neighbour lists up to this many loops (count; rebuilt sooner "
        "when a source point moved more than sigma/2)")
    dense_max_points: int = Field(3000, ge=2, description="above this M (count of source points), G defaults to "
                                  "Nystrom")
    dense_max_pairs: int = Field(16_000_000, ge=1, description="above this M*N (count of point pairs), P "
                                 "defaults to Nystrom+KD-tree")
    auto_nystrom_g: int = Field(300, ge=2, description="Nystrom samples for G chosen automatically (count)")
    auto_nystrom_p: int = Field(300, ge=2, description="Nystrom samples for P chosen automatically (count)")
    eig_rel_tol: float = Field(1e-12, gt=0.0, lt=1.0, description="dense G: eigenvalues kept above this * max "
                               "(fraction)")
    threads: int | None = Field(
        None, ge=1, description="threads for the E-step, the Nystrom affinities and the KD-tree queries (count; "
        "None: every core this process may use); the result does not depend on it")
    blas_threads: int | None = Field(
        1, ge=1, description="cap on BLAS threads while running (count; None: leave as is); many small BLAS "
        "calls on a shared machine are far slower with more than one thread")

    @field_validator("downsample")
    @classmethod
    def _check_downsample(cls, v):
        if v is not None:
            parse_downsample(v)
        return v


@dataclass(frozen=True)
class BCPDResult:
    """Result of :func:`bcpd`; the same fields whatever the flags.

    Attributes
    ----------
    y : ndarray (M, D)         deformed source, target units: ``s * (Y + v) @ R.T + t``
    s : float                  scale (target units per source unit)
    R : ndarray (D, D)         rotation
    t : ndarray (D,)           translation, target units
    v : ndarray (M, D)         non-rigid displacement, source units (before s, R, t)
    sigma2 : float             final noise variance, target units^2
    sigma_normalized : float   final sigma in normalised units (as the reference prints it)
    n_iter : int               loops run
    converged : bool           stopped by the tolerance, not by ``max_iter``
    point_var : ndarray (M,)   posterior variance of each deformed point, per coordinate,
                               target units^2 (std = sqrt)
    query_y : ndarray (K, D)   deformed query points, target units ((0, D) when no query)
    query_std : ndarray (K,)   their per-coordinate posterior std, target units
    y_index : ndarray (M',)    source rows that were registered (all rows unless downsampled)
    x_index : ndarray (N',)    target rows that were registered
    rank_g : int               rank of the kernel basis used for G
    deformation : DisplacementField  the deformation of any other source-frame points:
                               ``deformation.transform(P[, return_std=True])`` (e.g. a full-density
                               model for display)
    timings : dict             seconds: normalize, downsample, kernel, loop, estep, mstep,
                               interpolate, total
    """

    y: np.ndarray
    s: float
    R: np.ndarray
    t: np.ndarray
    v: np.ndarray
    sigma2: float
    sigma_normalized: float
    n_iter: int
    converged: bool
    point_var: np.ndarray
    query_y: np.ndarray
    query_std: np.ndarray
    y_index: np.ndarray
    x_index: np.ndarray
    rank_g: int
    deformation: DisplacementField
    timings: dict = field(default_factory=dict)


@dataclass(frozen=True)
class BCPDInit:
    """A warm start for :func:`bcpd`: where an earlier fit left the source (target units).

    Attributes
    ----------
    y : ndarray (M', D)   the deformed positions of the source rows that are registered
    s : float             scale, R (D, D) rotation, t (D,) translation: the similarity part
    R : ndarray (D, D)
    t : ndarray (D,)
    sigma2 : float        the noise variance to start from (target units^2), instead of
                          ``gamma^2`` times the mean pair distance
    """

    y: np.ndarray
    s: float
    R: np.ndarray
    t: np.ndarray
    sigma2: float


# --------------------------------------------------------------------------- helpers
def _as_points(a, name: str, D: int | None = None) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise InputError(None, f"{name} must be an array of shape (n, D), got {a.shape}")
    if D is not None and a.shape[1] != D:
        raise InputError(None, f"{name} has {a.shape[1]} columns but the target has {D}")
    if not np.all(np.isfinite(a)):
        raise InputError(None, f"{name} contains NaN or inf; drop those rows first")
    return np.ascontiguousarray(a)


def _moments(P: np.ndarray) -> tuple[np.ndarray, float]:
    mu = P.mean(axis=0)
    sc = float(np.sqrt(np.sum((P - mu) ** 2) / P.size))
    return mu, (sc if sc > 0 else 1.0)


def _normalisation(X, Y, mode):
    if mode == "n":
        z = np.zeros(X.shape[1])
        return (z, 1.0), (z, 1.0)
    mx, sx = _moments(X)
    my, sy = _moments(Y)
    if mode == "e":
        return (mx, sx), (my, sy)
    if mode == "x":
        return (mx, sx), (mx, sx)
    return (my, sy), (my, sy)  # "y"


@dataclass
class _State:
    s: float
    R: np.ndarray
    t: np.ndarray
    sigma2: float


@dataclass
class _Neighbours:
    """KD-tree neighbour lists kept between loops while the source moves little."""

    idx: np.ndarray | None = None
    yh: np.ndarray | None = None
    radius: float = 0.0
    age: int = 0
    forced: bool = False  # the Nystrom E-step stalled: KD-tree from now on

    def get(self, X, yh, k, radius, sigma, max_age, workers):
        stale = (self.idx is None or self.age >= max_age or radius > self.radius
                 or float(np.max(np.abs(yh - self.yh))) > 0.5 * sigma)
        if stale:
            self.idx, self.yh, self.radius, self.age = knn(X, yh, k, radius, workers), yh.copy(), radius, 0
        self.age += 1
        return self.idx


def _estep(cfg: BCPDConfig, Xn, yh, st: _State, alpha, vol, nys_p, rng, nrm, nbrs: _Neighbours
           ) -> tuple[EStats, str]:
    sigma = np.sqrt(st.sigma2)
    normals = None if nrm is None else (nrm[0], nrm[1] @ st.R.T, cfg.normal_tau)
    if cfg.kdtree and (sigma < cfg.kdtree_sigma or nbrs.forced):
        radius = cfg.kdtree_radius * sigma
        idx = nbrs.get(Xn, yh, cfg.kdtree_k, radius, sigma, cfg.kdtree_reuse, n_workers(cfg.threads))
        return estep_kdtree(Xn, yh, st.sigma2, alpha, cfg.omega, vol, cfg.kdtree_k, radius,
                            normals=normals, idx=idx, workers=cfg.threads), "kdtree"
    if nys_p is not None:
        return estep_nystrom(Xn, yh, st.sigma2, alpha, cfg.omega, vol, nys_p, rng, cfg.threads), "nystrom"
    return estep_dense(Xn, yh, st.sigma2, alpha, cfg.omega, vol, normals=normals, workers=cfg.threads), "dense"


class _GSolver:
    """The displacement update ``w = c S Q^T rhs`` with ``S = (lmbd diag(1/lam) + c Q^T diag(nu) Q)^-1``.

    Solved in the scaled form ``S = L^1/2 B^-1 L^1/2`` with ``B = lmbd I + c L^1/2 Q^T diag(nu) Q L^1/2``
    (well conditioned however small the eigenvalues). ``B`` costs ``O(M r^2)`` to form and ``O(r^3)``
    to factor; for a large rank ``r`` (a dense imq kernel keeps ~2/3 of the spectrum) that is most of
    a loop, so from ``PCG_MIN_RANK`` on, a loop solves ``B z = b`` by conjugate gradients (each
    product with ``B`` is ``O(M r D)``), stopped at a relative residual of ``PCG_TOL`` (the rounding
    level of the direct solve). The preconditioner is first the diagonal of ``B`` at the mean of
    ``nu`` (``lmbd + c mean(nu) lam (Q^T Q)_ii``: exact while ``nu`` is nearly uniform, as it is
    while sigma is large; one or two iterations then, and no factor at all); once that needs more
    than ``PCG_REFRESH`` iterations (or fails in ``PCG_MAX_ITER``), the Cholesky factor of an
    earlier loop's ``B``, rebuilt when it needs more than ``PCG_REFRESH`` iterations, until even a
    fresh factor does.

    Where ``M^3 / 3 < M r^2 + r^3 / 3`` (a high rank, ``r > ~0.55 M``) the loops that CG no longer
    serves solve the same update in the ``M x M`` form instead: by the push-through identity
    ``w = c diag(lam) Q^T N^1/2 A^-1 N^1/2 xt`` with ``A = lmbd I + c N^1/2 G N^1/2``,
    ``N = diag(nu)``, ``G = Q diag(lam) Q^T`` (built once) and ``N^1/2 xt = rhs / sqrt(nu)``: ``A``
    is a scaled copy of ``G`` (``O(M^2)``, rows with ``nu = 0`` left out) and its Cholesky factor
    costs less than the Gram matrix of ``B`` and its factor together. ``A`` and ``B`` have the same
    spectrum above ``lmbd``, so both are as well conditioned.

    The posterior ``S`` (needed at the end, and every loop with ``use_covariance``) always comes
    from an exact factor of the last loop's ``B``. For ``M, r <= NUMPY_LINALG_MAX`` ``B`` is solved by
    numpy (one LU solve; no scipy import, little call overhead).

    The ``O(M r^2)`` Gram matrix is summed over fixed row ranges of ``Q``, one thread each
    (single-threaded BLAS inside: OpenBLAS' own threads lose badly on a loaded machine), so
    the result does not depend on ``workers``.
    """

    def __init__(self, Q, lam, lmbd, workers=None, iterative=True):
        self.Q, self.lmbd, self.workers = Q, lmbd, workers
        self.lam = lam
        self.ls = np.sqrt(lam)
        M, r = Q.shape
        # the M x M form where its Cholesky (M^3 / 3) costs less than the Gram and Cholesky of
        # B (M r^2 + r^3 / 3), with no posterior wanted every loop (iterative False means -a)
        self.mspace = iterative and M > NUMPY_LINALG_MAX and 3 * M * r * r + r ** 3 > M ** 3
        self.G = None        # Q diag(lam) Q^T, built on the first M x M solve
        self.A = None        # the M x M matrix's buffer, factored in place
        self.n_mspace = 0
        self.iterative = iterative and len(lam) >= PCG_MIN_RANK
        self.small = M <= NUMPY_LINALG_MAX and r <= NUMPY_LINALG_MAX
        # Q L^1/2, rows contiguous
        self.Qs = np.ascontiguousarray(Q * self.ls) if self.iterative or self.small else None
        self.q2 = np.einsum("ij,ij->j", Q, Q) if self.iterative else None  # diag(Q^T Q) (1 for eigenvectors)
        self.cho = None      # Cholesky factor of B at some loop's (nu, c) (small r: B itself)
        self.fresh = False   # ... at the last loop's
        self.stale = False   # the next loop refactors
        self.uses = 0        # CG solves with the factor
        self.last = None     # the last loop's (nu, c)
        self.n_factor = self.n_pcg = 0

    def _factor(self, nu, c):
        """The factor of ``B`` at ``(nu, c)``: scipy's Cholesky factor, or for ``r <=
        NUMPY_LINALG_MAX`` the symmetric ``B`` itself (one numpy LU solve per loop costs less than
        a factor and two solves at that size, and needs no scipy)."""
        Q, ls = self.Q, self.ls
        r = len(ls)
        sq = np.sqrt(np.maximum(nu, 0.0))
        self.n_factor += 1
        if self.small:
            # c (Q L^1/2)^T diag(nu) (Q L^1/2) + lmbd I: numpy's A^T A is a symmetric rank-k
            # update, so B comes out exactly symmetric
            Qw = self.Qs * sq[:, None]
            B = Qw.T @ Qw
            B *= c
            B[np.diag_indices(r)] += self.lmbd
            return B
        # lower triangle of c L^1/2 Q^T diag(nu) Q L^1/2 + lmbd I by symmetric rank-k updates
        import scipy.linalg.blas

        def gram(lo, hi):
            return scipy.linalg.blas.dsyrk(c, Q[lo:hi] * sq[lo:hi, None], trans=1, lower=1)

        parts = map_ranges(gram, len(Q), len(Q) * r * r // GRAM_WORK_PER_ENTRY, self.workers)
        B = parts[0]
        for p in parts[1:]:
            B += p
        B *= ls[:, None]
        B *= ls[None, :]
        B[np.diag_indices(r)] += self.lmbd
        if r <= NUMPY_LINALG_MAX:
            return np.tril(B) + np.tril(B, -1).T
        import scipy.linalg

        return scipy.linalg.cho_factor(B, lower=True, check_finite=False)

    def _pcg(self, nu, c, b):
        """``B^-1 b`` (r, D) by preconditioned CG from the stored factor, or without one from the
        diagonal of ``B`` at the mean of ``nu``; None if it fails."""
        from ._bcpd_jit import weighted_gram_apply

        nu = np.ascontiguousarray(np.maximum(nu, 0.0))
        Qs, lmbd, cho = self.Qs, self.lmbd, self.cho
        if cho is None:
            dinv = (1.0 / (lmbd + c * float(nu.mean()) * self.q2 * self.lam))[:, None]

            def precond(v):
                return dinv * v
        else:
            def precond(v):
                return _cho_solve(cho, v)

        def apply(x):
            xT = np.ascontiguousarray(x.T)
            parts = map_ranges(lambda lo, hi: weighted_gram_apply(Qs, nu, xT, lo, hi), len(Qs), Qs.size,
                               self.workers)
            g = parts[0]
            for q in parts[1:]:
                g += q
            return lmbd * x + c * g.T

        x = precond(b)
        res = b - apply(x)
        z = precond(res)
        p = z.copy()
        rz = np.einsum("ij,ij->j", res, z)
        for it in range(1, PCG_MAX_ITER + 1):
            active = np.sqrt(np.einsum("ij,ij->j", z, z)) > PCG_TOL * np.sqrt(np.einsum("ij,ij->j", x, x))
            if not active.any():
                self.n_pcg += it - 1
                return x, it - 1
            Ap = apply(p)
            pAp = np.einsum("ij,ij->j", p, Ap)
            alpha = np.where(active & (pAp > 0), rz / np.where(pAp > 0, pAp, 1.0), 0.0)
            x += alpha * p
            res -= alpha * Ap
            z = precond(res)
            rz_new = np.einsum("ij,ij->j", res, z)
            beta = np.where(active & (rz != 0), rz_new / np.where(rz != 0, rz, 1.0), 0.0)
            p = z + beta * p
            rz = rz_new
        return None, PCG_MAX_ITER

    def _solve_mspace(self, nu, rhs, c):
        """``w`` through the ``M x M`` form (see the class docstring), from a fresh factor."""
        import scipy.linalg

        from ._bcpd_jit import scaled_lower

        if self.G is None:
            Ql = self.Q * self.ls
            self.G = Ql @ Ql.T  # Q diag(lam) Q^T: the G the basis represents
        act = np.flatnonzero(nu > 0)
        sq = np.sqrt(nu[act])
        if self.A is None or len(self.A) != len(act):
            self.A = np.empty((len(act), len(act)))
        # lower triangle of A (C order) = upper triangle of A^T (Fortran order): LAPACK's in place
        scaled_lower(self.G, act, sq, float(c), float(self.lmbd), self.A)
        cho = scipy.linalg.cho_factor(self.A.T, lower=False, overwrite_a=True, check_finite=False)
        u = np.zeros_like(rhs)
        u[act] = sq[:, None] * scipy.linalg.cho_solve(cho, rhs[act] / sq[:, None], check_finite=False)
        self.n_mspace += 1
        self.fresh = False
        return c * self.lam[:, None] * (self.Q.T @ u)

    def solve(self, nu, rhs, c):
        """``w`` (r, D) for this loop's ``nu`` (M,), ``rhs`` (M, D) and ``c = s^2 / sigma^2``."""
        self.last = (nu, c)
        if self.mspace and not self.iterative:
            return self._solve_mspace(nu, rhs, c)
        ls = self.ls
        b = ls[:, None] * (self.Q.T @ rhs)
        if self.iterative and not self.stale:
            z, n_it = self._pcg(nu, c, b)
            self.uses += 1
            slow = z is None or n_it > PCG_REFRESH
            if slow and (self.mspace or (self.cho is not None and self.uses == 1)):
                # even the last loop's factor needs many iterations: B now changes too fast for CG to
                # pay (where the M x M solve is cheaper than a refactor, no factor is tried)
                self.iterative = False
            self.stale = slow  # the next loop (if still iterative) refactors
            if z is not None:
                self.fresh = False
                return c * ls[:, None] * z
            if self.mspace and not self.iterative:
                return self._solve_mspace(nu, rhs, c)
        self.cho = self._factor(nu, c)
        self.fresh, self.stale, self.uses = True, False, 0
        return c * ls[:, None] * _cho_solve(self.cho, b)

    def posterior_S(self) -> np.ndarray:
        """``S = L^1/2 B^-1 L^1/2`` (r, r) at the last loop's ``B``."""
        if not self.fresh:
            self.cho, self.fresh = self._factor(*self.last), True
        return _posterior_S(self.cho, self.ls)


def _cho_solve(cho, b):
    """``B^-1 b`` from :meth:`_GSolver._factor`'s factor (``B`` itself for small ``r``)."""
    if isinstance(cho, np.ndarray):
        return np.linalg.solve(cho, b)
    import scipy.linalg

    return scipy.linalg.cho_solve(cho, b, check_finite=False)


def _posterior_S(cho, ls) -> np.ndarray:
    """``S = L^1/2 B^-1 L^1/2`` from the factor of ``B`` (see :class:`_GSolver`); for a Cholesky
    factor by LAPACK's inverse from it (``2 r^3 / 3``, a third of ``r`` triangular solves)."""
    if isinstance(cho, np.ndarray):
        return ls[:, None] * _cho_solve(cho, np.diag(ls))
    from scipy.linalg import lapack

    c, lower = cho
    inv, info = lapack.dpotri(c, lower=int(lower))
    if info != 0:
        return ls[:, None] * _cho_solve(cho, np.diag(ls))
    inv = np.tril(inv) + np.tril(inv, -1).T if lower else np.triu(inv) + np.triu(inv, 1).T
    inv *= ls[:, None]
    inv *= ls[None, :]
    return inv


def _det(A: np.ndarray) -> float:
    """``det(A)``; written out for 2 x 2 and 3 x 3 (a tenth of ``np.linalg.det``'s call cost)."""
    if A.shape == (2, 2):
        (a, b), (c, d) = A.tolist()
        return a * d - b * c
    if A.shape == (3, 3):
        (a, b, c), (d, e, f), (g, h, i) = A.tolist()
        return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return float(np.linalg.det(A))


def _rotation(Sxu: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(Sxu)
    C = np.ones(len(Sxu))
    C[-1] = np.sign(_det(U @ Vt)) or 1.0
    return (U * C) @ Vt


# --------------------------------------------------------------------------- main
def bcpd(X, Y, config: BCPDConfig | None = None, query=None, *, normals_x=None, normals_y=None,
         init: BCPDInit | None = None) -> BCPDResult:
    """Register source ``Y`` onto target ``X`` with BCPD (or BCPD++ with ``config.downsample``).

    Parameters
    ----------
    X : array_like, shape (N, D)
        Target points (fixed), any units (mm in batloc).
    Y : array_like, shape (M, D)
        Source points (moved).
    config : BCPDConfig, optional
        Parameters (defaults: the reference program's).
    query : array_like, shape (K, D), optional
        Extra points in the source's frame (e.g. support points) to carry along with the
        deformation by Gaussian-process interpolation (BCPD++); they do not take part in the
        registration.
    normals_x, normals_y : array_like, shape (N, D) and (M, D), optional
        Unit surface normals of target and source (sign free). Given both, the matching
        probabilities also weigh normal agreement, ``exp((|n_x . R n_y| - 1) / normal_tau)``
        (a von Mises-Fisher-like factor of fixed concentration; not in the reference program):
        points on a face are not drawn to a neighbouring face at right angles.
    init : BCPDInit, optional
        Start from an earlier fit (displacement, similarity and sigma^2) instead of the rest
        state; the loop then needs few iterations (``min_iter`` still applies).

    Returns
    -------
    BCPDResult
        ``y`` (M, D) deformed source in target units, the similarity ``s, R, t``, ``v``,
        ``point_var`` (M,) and, for the query, ``query_y`` (K, D) and ``query_std`` (K,).

    Raises
    ------
    InputError
        For arrays of the wrong shape or with NaN/inf.

    Examples
    --------
    A grid shifted by 0.5 and stretched by 10 % along x, recovered:

    >>> import numpy as np
    >>> g = np.stack(np.meshgrid(*[np.linspace(-1.0, 1.0, 6)] * 3), -1).reshape(-1, 3)
    >>> X = g * [1.1, 1.0, 1.0] + 0.5
    >>> res = bcpd(X, g, BCPDConfig(max_iter=200))
    >>> bool(np.abs(res.y - X).max() < 0.05)
    True
    """
    cfg = config or BCPDConfig()
    if cfg.blas_threads is None:
        return _bcpd(X, Y, cfg, query, normals_x, normals_y, init)
    if max(len(X), len(Y)) > NUMPY_LINALG_MAX:
        # scipy.linalg brings its own OpenBLAS: load it now, or the limit below misses it on the
        # first large call of a process (which then ran multi-threaded BLAS: slower on a shared
        # machine, and rounded differently from every later call)
        import scipy.linalg  # noqa: F401
    with _blas_controller().limit(limits=cfg.blas_threads, user_api="blas"):
        return _bcpd(X, Y, cfg, query, normals_x, normals_y, init)


_BLAS_CONTROLLER: tuple = (-1, None)


def _blas_controller():
    """A ``threadpoolctl.ThreadpoolController`` kept while no module has been imported since it
    was made (finding the loaded BLAS libraries costs ~0.3-1.5 ms, a twentieth of a small
    registration; a new import may have brought another BLAS, so it is made again then)."""
    global _BLAS_CONTROLLER
    if _BLAS_CONTROLLER[0] != len(sys.modules):
        from threadpoolctl import ThreadpoolController

        _BLAS_CONTROLLER = (len(sys.modules), ThreadpoolController())
    return _BLAS_CONTROLLER[1]


def _warm_state(init: BCPDInit, st: _State, Yr, mx, sx, my, sy):
    """Set ``st`` (normalised units) from a data-unit warm start; returns the displacement
    ``v`` and positions ``yh`` of the registered source rows (normalised)."""
    y0 = np.asarray(init.y, float)
    if y0.shape != Yr.shape:
        raise InputError(None, f"the warm start has {y0.shape} positions for {Yr.shape} source points")
    R = np.asarray(init.R, float)
    st.R = R.copy()
    st.s = float(init.s) * sy / sx
    st.t = (np.asarray(init.t, float) - mx + float(init.s) * (R @ my)) / sx
    st.sigma2 = float(init.sigma2) / (sx * sx)
    yh = (y0 - mx) / sx
    v = ((yh - st.t) @ R) / st.s - Yr  # yh = s (Y + v) R^T + t
    return v, yh


def _unit_normals(n, name: str, rows: int, D: int) -> np.ndarray:
    n = _as_points(n, name, D)
    if len(n) != rows:
        raise InputError(None, f"{name} has {len(n)} rows, expected {rows}")
    return unit(n, eps=1e-300)  # a zero row stays zero


def _bcpd(X, Y, cfg: BCPDConfig, query, normals_x, normals_y, init: BCPDInit | None = None) -> BCPDResult:
    t_start = time.perf_counter()
    tim = dict.fromkeys(("normalize", "downsample", "kernel", "loop", "estep", "mstep",
                         "interpolate", "total"), 0.0)
    X = _as_points(X, "target X")
    N, D = X.shape
    Y = _as_points(Y, "source Y", D)
    M = len(Y)
    Qry = None if query is None else _as_points(query, "query", D)
    if (normals_x is None) != (normals_y is None):
        raise InputError(None, "give normals for both point sets or for neither")
    if normals_x is not None:
        normals_x = _unit_normals(normals_x, "normals_x", N, D)
        normals_y = _unit_normals(normals_y, "normals_y", M, D)
    rng = np.random.default_rng(cfg.seed)

    (mx, sx), (my, sy) = _normalisation(X, Y, cfg.normalize)
    Xn = (X - mx) / sx
    Yn = (Y - my) / sy
    tim["normalize"] = time.perf_counter() - t_start

    # ---- BCPD++ downsampling
    t0 = time.perf_counter()
    x_index, y_index = np.arange(N), np.arange(M)
    if cfg.downsample is not None:
        spec = parse_downsample(cfg.downsample)
        if spec.target:
            x_index = downsample_indices(Xn, spec.n, spec.voxel, rng)
        if spec.source:
            y_index = downsample_indices(Yn, spec.n, spec.voxel, rng)
    Xr, Yr = Xn[x_index], Yn[y_index]
    nrm = None if normals_x is None else (normals_x[x_index], normals_y[y_index])
    Nr, Mr = len(Xr), len(Yr)
    tim["downsample"] = time.perf_counter() - t0

    # ---- kernel basis for G
    t0 = time.perf_counter()
    nys_g = cfg.nystrom_g
    if nys_g is None and Mr > cfg.dense_max_points:
        nys_g = cfg.auto_nystrom_g
        log.info("M=%d > dense_max_points=%d: Nystrom for G with %d samples", Mr,
                 cfg.dense_max_points, nys_g)
    if nys_g is not None and nys_g < Mr:
        basis, Q = nystrom_basis(Yr, cfg.kernel, cfg.beta, nys_g, rng)
    else:
        basis, Q = exact_basis(Yr, cfg.kernel, cfg.beta, cfg.eig_rel_tol)
    lam = basis.lam
    nys_p = cfg.nystrom_p
    use_kd = cfg.kdtree
    if nys_p is None and not use_kd and Mr * Nr > cfg.dense_max_pairs:
        nys_p, use_kd = cfg.auto_nystrom_p, True
        log.info("M*N=%d > dense_max_pairs: Nystrom P (%d) then KD-tree", Mr * Nr, nys_p)
    if use_kd != cfg.kdtree:
        cfg_loop = cfg.model_copy(update={"kdtree": use_kd})
    else:
        cfg_loop = cfg
    tim["kernel"] = time.perf_counter() - t0

    # ---- initial state
    t0 = time.perf_counter()
    s_fixed = sy / sx  # s (normalised) that makes the transform unit-scale in data units
    if cfg.transform == "similarity":
        st = _State(1.0, np.eye(D), np.zeros(D), 1.0)
    elif cfg.transform == "rigid":
        st = _State(s_fixed, np.eye(D), np.zeros(D), 1.0)
    else:
        st = _State(s_fixed, np.eye(D), (my - mx) / sx, 1.0)
    yh = st.s * Yr @ st.R.T + st.t
    d2_mean = (np.sum(Xr ** 2) / Nr + np.sum(yh ** 2) / Mr
               - 2.0 * float(Xr.mean(axis=0) @ yh.mean(axis=0)))
    st.sigma2 = cfg.gamma ** 2 * max(d2_mean, 1e-300) / D
    vol = float(np.prod(np.ptp(Xr, axis=0)))
    vol = vol if vol > 0 else 1.0
    alpha = np.full(Mr, 1.0 / Mr)
    uniform_alpha = cfg.kappa >= 1e15
    xx = np.einsum("ij,ij->i", Xr, Xr)
    v = np.zeros_like(Yr)
    if init is not None:
        v, yh = _warm_state(init, st, Yr, mx, sx, my, sy)
    w = np.zeros((len(lam), D))
    sig2m = np.zeros(Mr)
    sigma_prev = np.sqrt(st.sigma2)
    converged = False
    n_iter = 0
    gs = _GSolver(Q, lam, cfg.lmbd, cfg.threads, iterative=not cfg.use_covariance)
    nbrs = _Neighbours()
    best_nys, since_best = np.inf, 0
    for it in range(cfg.max_iter):
        n_iter = it + 1
        te = time.perf_counter()
        a_eff = alpha
        if cfg.use_covariance and it > 0:
            a_eff = alpha * np.exp(-0.5 * st.s ** 2 * D * sig2m / st.sigma2)
            a_eff = np.maximum(a_eff, np.finfo(float).tiny)
        est, mode = _estep(cfg_loop, Xr, yh, st, a_eff, vol, nys_p, rng, nrm, nbrs)
        tm = time.perf_counter()
        tim["estep"] += tm - te
        nu, PX = est.nu, est.PX
        Np = float(nu.sum())
        if not Np > 1e-12:
            log.warning("BCPD: no target point matches any source point (sigma=%.3g); stopping",
                        np.sqrt(st.sigma2))
            break
        # ---- displacement posterior
        c = st.s ** 2 / st.sigma2
        rhs = ((PX - nu[:, None] * st.t) @ st.R) / st.s - nu[:, None] * Yr  # diag(nu)(T^-1(xhat) - y)
        w = gs.solve(nu, rhs, c)
        v = Q @ w
        u = Yr + v
        sbar2 = 0.0
        if cfg.use_covariance:
            S = gs.posterior_S()
            sig2m = np.einsum("ij,ij->i", Q @ S, Q)
            sbar2 = float(nu @ sig2m) / Np
        if not uniform_alpha:
            from scipy.special import digamma

            alpha = np.exp(digamma(cfg.kappa + nu) - digamma(cfg.kappa * Mr + Np))
        # ---- similarity transform
        if cfg.transform != "none":
            xbar = PX.sum(axis=0) / Np
            ubar = (nu @ u) / Np
            uc = u - ubar
            Sxu = (PX - nu[:, None] * xbar).T @ uc / Np
            R = _rotation(Sxu)
            if cfg.transform == "similarity":
                Suu = float(nu @ np.einsum("ij,ij->i", uc, uc)) / Np + D * sbar2
                s = float(np.trace(R.T @ Sxu)) / Suu
                st.s = s if s > 0 else st.s
            st.R = R
            st.t = xbar - st.s * (R @ ubar)
        yh = st.s * u @ st.R.T + st.t
        # ---- noise
        xpx = float(est.nup @ xx) if est.pxx is None else float(est.pxx.sum())
        s2 = (xpx - 2.0 * float(np.sum(PX * yh))
              + float(nu @ np.einsum("ij,ij->i", yh, yh))) / (Np * D)
        s2 += st.s ** 2 * sbar2
        if not (np.isfinite(s2) and s2 > 1e-16):
            # only an approximate E-step (Nystrom) can make this happen: keep sigma, hand over
            log.warning("BCPD loop %d (%s): sigma^2 update %.3g is not positive; kept %.3g", n_iter,
                        mode, s2, st.sigma2)
            nbrs.forced = cfg_loop.kdtree
            s2 = st.sigma2
        st.sigma2 = s2
        tim["mstep"] += time.perf_counter() - tm
        sigma = np.sqrt(st.sigma2)
        if mode == "nystrom" and cfg_loop.kdtree and sigma < 0.5:
            if sigma < 0.99 * best_nys:
                best_nys, since_best = sigma, 0
            else:
                since_best += 1
                if since_best >= cfg.kdtree_stall:
                    log.debug("loop %d: Nystrom stalled at sigma=%.4g; KD-tree from now on", n_iter, sigma)
                    nbrs.forced = True
        if log.isEnabledFor(logging.DEBUG):
            log.debug("loop %d (%s): sigma=%.6g s=%.6g Np=%.1f", n_iter, mode, sigma, st.s, Np)
        if n_iter >= cfg.min_iter and (sigma < cfg.tol or abs(sigma - sigma_prev) < cfg.tol):
            converged = True
            break
        sigma_prev = sigma
    tim["loop"] = time.perf_counter() - t0

    # ---- posterior covariance, interpolation, denormalisation
    t0 = time.perf_counter()
    if gs.last is None:  # no loop completed
        S = np.diag(lam) / cfg.lmbd
    else:
        S = gs.posterior_S()
        if not np.all(np.isfinite(S)):
            S = np.diag(lam) / cfg.lmbd
    full_source = len(y_index) == M
    if full_source:
        v_all = v
        var_all = posterior_var_from_features(Q, S, basis, cfg.lmbd)
    else:
        v_all, var_all = interpolate(Yn, basis, w, S, cfg.lmbd)
    if Qry is not None:
        qn = (Qry - my) / sy
        vq, varq = interpolate(qn, basis, w, S, cfg.lmbd)
    else:
        qn = np.zeros((0, D))
        vq, varq = np.zeros((0, D)), np.zeros(0)
    unit = sx * st.s  # normalised displacement -> target units
    y_out = sx * (st.s * (Yn + v_all) @ st.R.T + st.t) + mx
    qy = sx * (st.s * (qn + vq) @ st.R.T + st.t) + mx
    s_out = sx * st.s / sy
    t_out = sx * st.t + mx - s_out * (st.R @ my)
    tim["interpolate"] = time.perf_counter() - t0
    tim["total"] = time.perf_counter() - t_start
    log.debug("G solves: %d factorisations, %d CG iterations, %d M x M solves", gs.n_factor, gs.n_pcg,
              gs.n_mspace)
    return BCPDResult(
        y=y_out, s=float(s_out), R=st.R.copy(), t=t_out, v=v_all * sy,
        sigma2=float(st.sigma2 * sx * sx), sigma_normalized=float(np.sqrt(st.sigma2)),
        n_iter=n_iter, converged=converged, point_var=var_all * unit * unit,
        query_y=qy, query_std=np.sqrt(varq) * unit, y_index=y_index, x_index=x_index,
        rank_g=int(len(lam)), timings=tim,
        deformation=DisplacementField(basis, w, S, cfg.lmbd, mx, sx, my, sy, st.s, st.R.copy(), st.t.copy()),
    )
