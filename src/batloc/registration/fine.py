"""The pipeline's fine stage: non-rigid registration of the posed reference onto the scan.

``fine_register`` runs the deform stage (:func:`batloc.registration.deform.fit_deformation`),
the same one :func:`batloc.pipeline.localize` runs: BCPD++ (the reference, already moved into
the camera frame by the coarse rigid pose, and the scan downsampled to about ``n_points`` each;
the support points carried along by the Gaussian-process interpolation, each with a posterior
standard deviation in mm), then, given the stack axis, the along-stack and sideways corrections.
The registration never runs at full density. ``FineConfig``, ``FineResult`` and
``DEFAULT_FINE_BCPD`` live in the private ``_fine`` (BCPD++ alone) and are public here.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..transforms import pca_normals
from ..types import Cloud
from ._fine import DEFAULT_FINE_BCPD, FineConfig, FineResult, _points
from .deform import DeformationFit, fit_deformation
from .lateral import LateralConfig
from .stack import StackConfig

__all__ = ["FineConfig", "FineResult", "fine_register", "DEFAULT_FINE_BCPD"]


def fine_register(reference, scan, query, config: FineConfig | None = None, *, reference_normals=None,
                  scan_normals=None, query_normals=None, stack_axis=None, stack: StackConfig | None = None,
                  lateral: LateralConfig | None = None) -> DeformationFit:
    """Deform the posed reference onto the scan and carry the support points along.

    Parameters
    ----------
    reference : array_like, shape (M, 3)
        Reference cloud in the camera frame after the coarse pose, mm.
    scan : array_like, shape (N, 3)
        Scan of the deformed module, camera frame, mm.
    query : array_like, shape (K, 3)
        Support points in the camera frame after the coarse pose, mm.
    config : FineConfig, optional
    reference_normals, scan_normals : array_like (M, 3) / (N, 3), optional
        Surface normals (the reference's outward, the scan's toward the camera); with
        ``config.use_normals`` the missing ones are estimated by PCA over ``normal_k``
        neighbours, at the downsampled points only.
    query_normals : array_like, shape (K, 3), optional
        The support points' outward normals (default: the nearest reference point's, or PCA's).
    stack_axis : array_like, shape (3,), optional
        The stack axis, camera frame: given (with ``reference_normals``), the along-stack and
        sideways corrections run as in :func:`batloc.localize`; without it, BCPD++ alone.
    stack, lateral : StackConfig, LateralConfig, optional
        The corrections' settings (default: their defaults, as every preset has them).

    Returns
    -------
    DeformationFit
        ``points``, ``sigma_posterior_mm``, ``normals`` (corrected where the corrections ran),
        ``model``; ``fine`` is BCPD++'s own :class:`FineResult` (``deformation``, ``n_iter``,
        ``residual_mm``, ``coverage``, ``timings``).

    Examples
    --------
    A box 60 x 40 x 100 mm whose stack grew 6 % along z:

    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> ref = rng.uniform(-0.5, 0.5, (3000, 3)) * [60.0, 40.0, 100.0]
    >>> ref[:, 0] = np.sign(ref[:, 0]) * 30.0  # two faces of the box
    >>> scan = ref * [1.0, 1.0, 1.06]
    >>> fit = fine_register(ref, scan, ref[:5], FineConfig(n_points=500))
    >>> fit.points.shape, fit.sigma_posterior_mm.shape
    ((5, 3), (5,))
    >>> bool(np.median(np.linalg.norm(fit.points - scan[:5], axis=1)) < 1.5)
    True
    """
    cfg = config or FineConfig()
    ref = _points(reference, "reference")
    scn = _points(scan, "scan")
    qry = _points(query, "query") if len(np.asarray(query)) else np.zeros((0, 3))
    ref_n = None if reference_normals is None else np.asarray(reference_normals, float)
    if query_normals is not None:
        qn = np.asarray(query_normals, float)
    elif not len(qry):
        qn = np.zeros((0, 3))
    elif ref_n is not None and ref_n.shape == ref.shape:
        qn = ref_n[cKDTree(ref).query(qry, k=1)[1]]
    else:
        qn = pca_normals(qry, ref, None, cfg.normal_k)
    axis = None if stack_axis is None else np.asarray(stack_axis, float)
    return fit_deformation(ref, ref_n, Cloud(scn, None if scan_normals is None else np.asarray(scan_normals, float)),
                           qry, qn, axis, fine=cfg, stack=stack or StackConfig(), lateral=lateral or LateralConfig())
