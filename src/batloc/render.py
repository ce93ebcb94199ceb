"""Headless (matplotlib Agg) pictures of meshes, clouds and simulated cases, written as PNG.

Everything is drawn in mm; files are written atomically.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .io import atomic_path
from .transforms import apply, unit

__all__ = ["shaded_face_colors", "draw_mesh", "render_mesh", "render_case"]

log = logging.getLogger(__name__)

#: Colours (RGB in [0, 1]) of the simulated module's part kinds.
PART_COLORS = {
    "cell": (0.55, 0.62, 0.72), "end_plate_bottom": (0.35, 0.36, 0.40), "end_plate_top": (0.35, 0.36, 0.40),
    "connector": (0.15, 0.15, 0.17), "terminal": (0.85, 0.55, 0.25), "busbar": (0.80, 0.45, 0.15),
    "strap": (0.70, 0.70, 0.66), "housing": (0.62, 0.66, 0.60),
}
_LIGHT = np.array([0.4, -0.5, 0.77])


def _figure(figsize):
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(figsize=figsize)


def shaded_face_colors(V: np.ndarray, F: np.ndarray, base: np.ndarray, light=_LIGHT) -> np.ndarray:
    """Per-face RGB (m, 3): ``base`` (m, 3) or (3,) times a two-sided Lambert term of the face normal."""
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    lam = np.abs(unit(n) @ unit(light))
    return np.clip(np.broadcast_to(base, (len(F), 3)) * (0.35 + 0.65 * lam)[:, None], 0, 1)


def draw_mesh(ax, V: np.ndarray, F: np.ndarray, colors: np.ndarray, *, elev: float = 22, azim: float = 55) -> None:
    """Draw a triangle mesh (V (n, 3), F (m, 3), mm) with per-face colours (m, 3) on a 3D axis."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ax.add_collection3d(Poly3DCollection(V[F], facecolors=colors, edgecolors="none", linewidths=0))
    _frame_axis(ax, V, elev, azim)


def _frame_axis(ax, P, elev, azim):
    lo, hi = P.min(0), P.max(0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(np.maximum(hi - lo, 1e-6))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x mm", fontsize=7)
    ax.set_ylabel("y mm", fontsize=7)
    ax.set_zlabel("z mm", fontsize=7)
    ax.tick_params(labelsize=6)


def _save(fig, path: str | Path, dpi: int) -> Path:
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return path


def render_mesh(V: np.ndarray, F: np.ndarray, path: str | Path, *, face_rgb: np.ndarray | None = None,
                title: str = "", elev: float = 22, azim: float = 55, dpi: int = 120) -> Path:
    """Render one mesh (mm) to a PNG; ``face_rgb`` (m, 3) or a uniform grey."""
    fig = _figure((6, 5))
    ax = fig.add_subplot(111, projection="3d")
    base = np.full((len(F), 3), 0.7) if face_rgb is None else np.asarray(face_rgb, float)
    draw_mesh(ax, np.asarray(V, float), np.asarray(F), shaded_face_colors(V, F, base), elev=elev, azim=azim)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return _save(fig, path, dpi)


def render_case(case, path: str | Path, *, max_points: int = 60_000, dpi: int = 120) -> Path:
    """Picture of a :class:`batloc.sim.SimCase`: the CAD by part, the deformed module coloured by
    displacement with the support points, the merged scan, and the first raw view's depth image.

    Parameters
    ----------
    case : batloc.sim.SimCase
    path : str or Path, the PNG to write
    max_points : int, scan points drawn at most (random subset)
    dpi : int

    Returns
    -------
    Path
    """
    from matplotlib import cm, colors

    V, F = case.reference_mesh
    Vd, _ = case.deformed_mesh
    kinds = np.asarray(case.part_kinds)[case.reference_part_ids]
    fig = _figure((13, 9.5))
    spec = case.module
    fig.suptitle(f"batloc digital twin: seed {case.seed}, {spec.kind} module, {spec.n_cells} cells, "
                 f"stack {case.deformation.stack_length_change_mm:+.2f} mm", fontsize=11)

    ax = fig.add_subplot(221, projection="3d")
    base = np.array([PART_COLORS.get(k, (0.7, 0.7, 0.7)) for k in kinds])
    draw_mesh(ax, V, F, shaded_face_colors(V, F, base))
    ax.set_title("CAD reference (reference.stl), by part", fontsize=9)

    ax = fig.add_subplot(222, projection="3d", computed_zorder=False)
    disp = np.linalg.norm(Vd - V, axis=1)[F].mean(axis=1)
    norm = colors.Normalize(0, max(float(disp.max()), 1e-6))
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    draw_mesh(ax, Vd, F, shaded_face_colors(Vd, F, cmap(norm(disp))[:, :3]))
    e, a = np.radians(22), np.radians(55)
    front = case.points.normals @ [np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)] > 0.05
    vis = case.truth.visible
    P = case.points_deformed
    ax.scatter(*P[vis & front].T, s=7, c="red", depthshade=False, zorder=5, label="support point (visible)")
    ax.scatter(*P[~vis & front].T, s=9, c="k", marker="x", depthshade=False, zorder=5,
               label="support point (hidden)")
    ax.legend(fontsize=6, loc="upper left")
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap=cmap), ax=ax, shrink=0.6, label="displacement mm")
    ax.set_title("deformed module (truth), support points", fontsize=9)

    ax = fig.add_subplot(223, projection="3d")
    S = apply(np.linalg.inv(case.reference_to_camera), case.scan.points)
    if len(S) > max_points:
        S = S[np.random.default_rng(0).choice(len(S), max_points, replace=False)]
    ax.scatter(*S.T, s=0.3, c=S[:, 2], cmap="turbo", depthshade=False, linewidths=0)
    _frame_axis(ax, Vd, 22, 55)
    ax.set_title(f"merged scan (scan.ply), {len(case.scan):,} points, shown in the reference frame", fontsize=9)

    ax = fig.add_subplot(224)
    a, cloud = case.views[0]
    rows, cols = case.camera.shape(case.config.stride)
    K = case.camera.K(case.config.stride)
    uv = apply(K, cloud.points, rotate_only=True)[:, :2] / cloud.points[:, 2:3]
    img = np.full((rows, cols), np.nan)
    c, r = np.clip(np.round(uv).astype(int), 0, [cols - 1, rows - 1]).T
    img[r, c] = cloud.points[:, 2]
    im = ax.imshow(img, cmap="magma_r", interpolation="nearest")
    fig.colorbar(im, ax=ax, shrink=0.7, label="depth z mm")
    ax.set_title(f"raw view at table angle {a:g} deg ({len(cloud):,} returns, camera frame)", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    return _save(fig, path, dpi)
