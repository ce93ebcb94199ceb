"""Robot engagement: tool frames at the support points, and milling paths on the deformed surface.

Tool frame convention (also in ``docs/engagement.md``), robot frame, right-handed:

- tool **z** = ``-n``: into the surface, ``n`` the outward unit normal of the deformed surface;
- tool **x** = the path direction projected perpendicular to z: the next support point of the
  point's path minus this one (the last point of a path uses its previous segment, i.e. this
  one minus the previous one). Where the point has no path (or the direction is parallel to z),
  x is the robot frame's +x axis projected perpendicular to z, or its +y axis where +x is
  within 25 degrees of z;
- tool **y** = z x x.

The quaternion ``(qw, qx, qy, qz)`` is the rotation whose matrix has columns x, y, z (tool
frame -> robot frame), with ``qw >= 0``.

Paths (:func:`follow_paths`): between consecutive support points of a path, the straight
segment in the reference frame is sampled, each sample projected onto the reference surface,
carried through the fitted field like the support points, and checked by the support points'
gates; nothing is smoothed, problems are flagged.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._threads import kd_query, kd_tree
from .io import write_text_atomic
from .result import LocalizedPath
from .transforms import apply, orient, pca_normals, unit

__all__ = ["tool_quaternions", "path_directions", "path_groups", "write_poses_csv", "PathField", "follow_paths",
           "projection_cloud", "project_to_surface",
           "POSES_HEADER"]

POSES_HEADER = "id,x,y,z,qw,qx,qy,qz,sigma_mm,status"
_FALLBACK_COS = np.cos(np.radians(25.0))


def _matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (K, 4) ``wxyz``, ``w >= 0``, of rotation matrices (K, 3, 3) (Shepperd's method)."""
    K = len(R)
    q = np.empty((K, 4))
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    pick = np.argmax(np.column_stack([tr, diag]), axis=1)  # 0: w largest, 1..3: x, y, z largest
    for k in range(K):
        m = R[k]
        if pick[k] == 0:
            s = 2.0 * np.sqrt(max(1.0 + tr[k], 1e-300))
            q[k] = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        elif pick[k] == 1:
            s = 2.0 * np.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 1e-300))
            q[k] = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        elif pick[k] == 2:
            s = 2.0 * np.sqrt(max(1.0 - m[0, 0] + m[1, 1] - m[2, 2], 1e-300))
            q[k] = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        else:
            s = 2.0 * np.sqrt(max(1.0 - m[0, 0] - m[1, 1] + m[2, 2], 1e-300))
            q[k] = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = unit(q)
    return np.where(q[:, :1] < 0, -q, q)


def tool_frames(normals: np.ndarray, directions: np.ndarray | None = None) -> np.ndarray:
    """Tool rotation matrices (K, 3, 3), columns tool x, y, z in the normals' frame (see the module doc)."""
    n = unit(np.asarray(normals, float).reshape(-1, 3))
    K = len(n)
    z = -n
    d = np.full((K, 3), np.nan) if directions is None else np.asarray(directions, float).reshape(K, 3)
    x = d - np.einsum("ij,ij->i", d, z)[:, None] * z
    length = np.linalg.norm(x, axis=1)
    dlen = np.linalg.norm(d, axis=1)
    bad = ~(length > 1e-6 * np.maximum(dlen, 1e-300))  # no path, or along z (NaN-safe)
    if bad.any():
        ax = np.where((np.abs(z[bad, 0]) < _FALLBACK_COS)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
        zb = z[bad]
        x[bad] = ax - np.einsum("ij,ij->i", ax, zb)[:, None] * zb
    x = unit(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=2)


def tool_quaternions(normals: np.ndarray, directions: np.ndarray | None = None) -> np.ndarray:
    """Tool orientations at support points, as unit quaternions.

    Parameters
    ----------
    normals : ndarray, shape (K, 3)
        Outward unit normals of the (deformed) surface, in the frame the tool pose is wanted in
        (the robot frame for a robot program).
    directions : ndarray, shape (K, 3), optional
        Path direction at each point (any length, same frame), NaN rows or None where a point
        has no path.

    Returns
    -------
    ndarray, shape (K, 4)
        ``(qw, qx, qy, qz)``, ``qw >= 0``: the rotation from the tool frame to the normals' frame;
        tool z = ``-normal`` (into the surface), tool x = the direction projected perpendicular to
        z (else that frame's +x axis projected, or +y where +x is within 25 degrees of z),
        tool y = z x x.
    """
    return _matrix_to_quaternion(tool_frames(normals, directions))


def path_groups(paths) -> dict[str, np.ndarray]:
    """Row indices of each named path, in file order (rows with an empty name belong to none)."""
    out: dict[str, list[int]] = {}
    for i, name in enumerate(paths or ()):
        if name:
            out.setdefault(name, []).append(i)
    return {k: np.asarray(v, int) for k, v in out.items()}


def path_directions(xyz: np.ndarray, paths) -> np.ndarray:
    """Direction of each point along its path (K, 3): the next point of the path minus this one,
    the last point's the previous segment; NaN rows for points on no path (or alone on theirs)."""
    P = np.asarray(xyz, float)
    d = np.full(P.shape, np.nan)
    for idx in path_groups(paths).values():
        if len(idx) < 2:
            continue
        seg = P[idx[1:]] - P[idx[:-1]]
        d[idx[:-1]] = seg
        d[idx[-1]] = seg[-1]
    return d


def write_poses_csv(path: str | Path, result) -> int:
    """Write one tool pose per ``ok`` support point in the robot frame, atomically.

    Columns ``id,x,y,z,qw,qx,qy,qz,sigma_mm,status`` (mm; quaternion as :func:`tool_quaternions`).
    A rejected result, or one without robot coordinates, gets the header only.

    Parameters
    ----------
    path : str or Path
    result : LocalizationResult

    Returns
    -------
    int
        Rows written (poses).
    """
    P = result.points
    lines = [POSES_HEADER]
    if result.localized and P.robot is not None and P.normal_robot is not None:
        q = tool_quaternions(P.normal_robot, path_directions(P.robot, P.paths))
        for i in np.flatnonzero(P.ok):
            vals = [*P.robot[i], *q[i]]
            lines.append(",".join([P.ids[i]] + [f"{v:.4f}" for v in vals[:3]] + [f"{v:.7f}" for v in vals[3:]]
                                  + [f"{P.sigma_mm[i]:.4f}", P.status[i]]))
    write_text_atomic(path, "\n".join(lines) + "\n")
    return len(lines) - 1


@dataclass(frozen=True)
class PathField:
    """How the pipeline carries reference-frame points onto the deformed module.

    Attributes
    ----------
    reference_points, reference_normals : ndarray, shape (M, 3)
        The reference samples the cameras can see and their outward normals (reference frame).
    surface : ndarray, shape (M', 3) or None
        Samples of the whole reference surface, hidden faces included: where they are far from
        any of ``reference_points`` (a face the module stands on), they join them with PCA
        normals. Path samples are projected onto the union.
    support_normals : ndarray, shape (K, 3)
        Outward unit normals of the support points (reference frame): they sign the surface
        normal along each segment.
    reference_to_camera : ndarray, shape (4, 4)
        The rigid pose.
    deform : callable or None
        The fitted field on camera-frame points of the posed reference, (S, 3) -> (S, 3);
        None for a rigid-only run.
    posterior_std : callable or None
        BCPD's GP posterior std (S,) at camera-frame points of the posed reference; None: a
        constant ``rigid_sigma_mm``.
    located : ndarray, shape (K, 3)
        The located support points (camera frame): path samples end on them exactly.
    located_normals : ndarray, shape (K, 3)
    located_sigma_post : ndarray, shape (K,)
        Their uncorrected posterior std (what the calibration starts from).
    verdict : callable
        ``(camera (S, 3), normals (S, 3), sigma_post (S,)) -> (sigma (S,), status (S,), seen (S,))``,
        the support points' uncertainty and gates applied to samples.
    to_frames : callable
        ``(camera (S, 3), normals (S, 3)) -> dict`` of ``object``/``robot`` and their normals
        (None where not calibrated).
    rigid_sigma_mm : float
    projection : tuple, optional
        :func:`projection_cloud` of the reference when it is at hand already (it depends on
        the reference alone); else computed here.
    """

    reference_points: np.ndarray
    reference_normals: np.ndarray
    surface: np.ndarray | None
    support_normals: np.ndarray
    reference_to_camera: np.ndarray
    deform: Callable | None
    posterior_std: Callable | None
    located: np.ndarray
    located_normals: np.ndarray
    located_sigma_post: np.ndarray
    verdict: Callable
    to_frames: Callable
    rigid_sigma_mm: float = 0.0
    projection: tuple | None = None  # projection_cloud(...) of the reference, when computed once already

    def carry(self, P_ref: np.ndarray, N_ref: np.ndarray):
        """Camera-frame positions, normals and posterior std of reference-frame points, by the field alone."""
        from .registration.deform import deformed_normals

        T = np.asarray(self.reference_to_camera, float)
        X = apply(T, P_ref)
        N = apply(T, N_ref, rotate_only=True)
        if self.deform is None:
            return X, unit(N), np.full(len(X), float(self.rigid_sigma_mm))
        Y = np.asarray(self.deform(X))
        std = np.asarray(self.posterior_std(X)) if self.posterior_std is not None \
            else np.full(len(X), float(self.rigid_sigma_mm))
        return Y, deformed_normals(self.deform, X, N), std


def project_to_surface(Q: np.ndarray, points: np.ndarray, normals: np.ndarray, tree=None, k: int = 6,
                       rounds: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Project points onto a sampled surface: onto the tangent plane, among the ``k`` nearest
    samples', that passes closest to the point (the face it lies on: near a step or an edge the
    nearest sample may be on the other face), a few rounds.

    Parameters
    ----------
    Q : ndarray, shape (S, 3)
    points, normals : ndarray, shape (M, 3)
        The surface samples and their unit normals (sign free).

    Returns
    -------
    projected : ndarray, shape (S, 3)
    normal : ndarray, shape (S, 3)
        The surface's unit normal there (signed like the chosen sample's).
    """

    tree = tree if tree is not None else kd_tree(points)
    X = np.array(Q, float, copy=True)
    n = np.zeros_like(X)
    rows = np.arange(len(X))
    for _ in range(rounds):
        d, j = kd_query(tree, X, k)
        nn = normals[j]  # (S, k, 3)
        off = np.einsum("skc,skc->sk", X[:, None, :] - points[j], nn)
        lateral = np.sqrt(np.maximum(d ** 2 - off ** 2, 0.0))
        best = np.argmin(np.abs(off) + 0.1 * lateral, axis=1)
        n = nn[rows, best]
        X = X - off[rows, best][:, None] * n
    return X, n


def projection_cloud(reference_points, reference_normals, surface) -> tuple:
    """What the milling paths are projected onto: the visible reference samples with their
    normals, and the hidden faces' samples of the whole surface with PCA normals; and a KD-tree
    over them. It depends on the reference alone (a ReferenceModel computes it once:
    ``ReferenceModel.projection_cloud``).

    Returns
    -------
    points (R, 3), normals (R, 3), cKDTree
    """

    P = np.asarray(reference_points, float)
    N = unit(np.asarray(reference_normals, float))
    S = None if surface is None else np.asarray(surface, float)
    if S is not None and len(S):
        vis = kd_tree(P)
        spacing = float(np.median(vis.query(P[:: max(1, len(P) // 2000)], k=2)[0][:, 1]))
        far = kd_query(vis, S)[0] > 1.5 * spacing
        if far.any():
            P, N = np.vstack([P, S[far]]), np.vstack([N, pca_normals(S, S)[far]])
    return P, N, kd_tree(P)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Inclusive (start, end) index runs where ``mask`` is True."""
    idx = np.flatnonzero(mask)
    if not len(idx):
        return []
    cut = np.flatnonzero(np.diff(idx) > 1)
    starts = np.r_[idx[0], idx[cut + 1]]
    ends = np.r_[idx[cut], idx[-1]]
    return list(zip(starts.tolist(), ends.tolist()))


def _where(vertices: np.ndarray, ids, a: int, b: int) -> str:
    """'between X and Y' for a sample run (a, b)."""
    ia = int(np.searchsorted(vertices, a, side="right") - 1)
    ib = int(np.searchsorted(vertices, b, side="left"))
    ia = min(max(ia, 0), len(ids) - 1)
    ib = min(max(ib, 0), len(ids) - 1)
    return f"at {ids[ia]}" if ia == ib else f"between {ids[ia]} and {ids[ib]}"


def _flags(ids, vertices, robot_like, sigma, status, seen, gates, max_spacing_mm, gap) -> list[str]:
    out = []
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(robot_like, axis=0), axis=1))]
    st = np.asarray(status)
    S = len(st)
    for a, b in _runs(st == "unseen"):
        out.append(f"samples {a}-{b} of {S} ({_where(vertices, ids, a, b)}, {arc[b] - arc[a]:.1f} mm of path) lie "
                   f"where the scan saw nothing ({int(seen[a:b + 1].min())} scan points within the seen radius, "
                   f"< {gates.min_seen_points}): not milled there without a re-scan.")
    for a, b in _runs(st == "uncertain"):
        out.append(f"samples {a}-{b} of {S} ({_where(vertices, ids, a, b)}, {arc[b] - arc[a]:.1f} mm of path) "
                   f"exceed the uncertainty gate (1-sigma up to {float(sigma[a:b + 1].max()):.2f} mm > "
                   f"{gates.max_sigma_mm} mm).")
    if len(gap) and gap.max() > max_spacing_mm:
        k = int(np.argmax(gap))
        out.append(f"samples {k} and {k + 1} ({_where(vertices, ids, k, k + 1)}) are {gap[k]:.2f} mm apart "
                   f"(> {max_spacing_mm} mm): the surface folds there (an edge the path cuts across).")
    return out


def follow_paths(ids, reference_xyz: np.ndarray, paths, field: PathField, gates, *, max_spacing_mm: float = 1.0,
                 start_spacing_mm: float = 0.5, max_rounds: int = 5) -> tuple[LocalizedPath, ...]:
    """Follow each milling path between its consecutive support points on the deformed surface.

    Parameters
    ----------
    ids : sequence of str, length K
        Support point ids.
    reference_xyz : ndarray, shape (K, 3)
        Support points on the CAD (reference frame, mm).
    paths : sequence of str, length K, or None
        Path name per point ('' where none); a path's rows, in order, are its order.
    field : PathField
    gates : GateConfig
        ``max_sigma_mm`` and ``min_seen_points`` decide each sample's status.
    max_spacing_mm : float
        Largest distance between consecutive samples (checked on the output's robot frame, or
        the camera frame without one; refined until it holds, flagged where it cannot).
    start_spacing_mm : float
        Initial spacing of the samples along each reference segment.
    max_rounds : int
        Refinement rounds (each halves the intervals still too long).

    Returns
    -------
    tuple of LocalizedPath
        One per path name with at least two support points, in order of first appearance.
    """
    groups = {k: v for k, v in path_groups(paths).items() if len(v) >= 2}
    if not groups:
        return ()
    Rp, Rn, tree = field.projection if field.projection is not None else \
        projection_cloud(field.reference_points, field.reference_normals, field.surface)
    ref_xyz = np.asarray(reference_xyz, float)
    ids = tuple(ids)
    # the field alone at the support points, to tie each segment's ends to the located points
    Y0, _, std0 = field.carry(ref_xyz, unit(np.asarray(field.support_normals, float)))
    resid = np.asarray(field.located, float) - Y0
    extra_var = np.maximum(np.asarray(field.located_sigma_post, float) ** 2 - std0 ** 2, 0.0)

    out = []
    for name, idx in groups.items():
        # parameters: segment j (between idx[j] and idx[j+1]) at fraction t in [0, 1]
        seg = [np.linspace(0.0, 1.0, max(2, int(np.ceil(np.linalg.norm(ref_xyz[b] - ref_xyz[a]) /
                                                        start_spacing_mm)) + 1))
               for a, b in zip(idx[:-1], idx[1:])]
        for _ in range(max_rounds + 1):
            res = _evaluate(seg, idx, ref_xyz, field, Rp, Rn, tree, resid, extra_var)
            pos = res["frames"].get("robot")
            pos = res["camera"] if pos is None else pos
            gap = np.linalg.norm(np.diff(pos, axis=0), axis=1)
            if not len(gap) or gap.max() <= max_spacing_mm:
                break
            new = []
            o = 0
            for t in seg:  # halve the intervals that are too long
                g = gap[o:o + len(t) - 1]
                mids = (t[:-1] + t[1:])[g > max_spacing_mm] / 2.0
                new.append(np.sort(np.r_[t, mids]))
                o += len(t) - 1
            seg = new
        sigma, status, seen = field.verdict(res["camera"], res["normals"], res["sigma_post"])
        status = tuple(str(s) for s in status)
        vid = res["vertices"]
        pids = tuple(ids[i] for i in idx)
        flags = _flags(pids, vid, pos, np.asarray(sigma), status, np.asarray(seen), gates, max_spacing_mm, gap)
        fr = res["frames"]
        out.append(LocalizedPath(name, pids, vid, res["reference"], res["camera"], np.asarray(sigma, float), status,
                                 tuple(flags), fr.get("object"), fr.get("robot"), res["normals"],
                                 fr.get("normal_object"), fr.get("normal_robot")))
    return tuple(out)


def _evaluate(seg, idx, ref_xyz, field: PathField, Rp, Rn, tree, resid, extra_var) -> dict:
    """Samples of one path at the given segment parameters: reference, camera, normals, sigma_post."""
    refs, ts, segs = [], [], []
    for j, t in enumerate(seg):
        a, b = idx[j], idx[j + 1]
        tt = t if j == len(seg) - 1 else t[:-1]  # each vertex once
        refs.append(ref_xyz[a] + np.outer(tt, ref_xyz[b] - ref_xyz[a]))
        ts.append(tt)
        segs.append(np.full(len(tt), j))
    R = np.concatenate(refs)
    t = np.concatenate(ts)
    s = np.concatenate(segs)
    is_vertex = (t == 0.0) | ((s == len(seg) - 1) & (t == 1.0))
    Rproj, Nref = project_to_surface(R, Rp, Rn, tree)
    Rproj[is_vertex] = R[is_vertex]  # support points stay where the file puts them
    a, b = idx[s], idx[s + 1]
    w = t[:, None]
    outward = (1.0 - w) * field.support_normals[a] + w * field.support_normals[b]
    Nref = orient(Nref, outward)
    cam, nrm, std = field.carry(Rproj, Nref)
    cam = cam + (1.0 - w) * resid[a] + w * resid[b]
    sig_post = np.sqrt(std ** 2 + (1.0 - t) * extra_var[a] + t * extra_var[b])
    vertices = np.r_[np.flatnonzero(t == 0.0), len(t) - 1]
    # the support points themselves: exactly as located
    cam[vertices] = field.located[idx]
    nrm[vertices] = field.located_normals[idx]
    sig_post[vertices] = field.located_sigma_post[idx]
    return {"reference": Rproj, "camera": cam, "normals": nrm, "sigma_post": sig_post, "vertices": vertices,
            "frames": field.to_frames(cam, nrm)}
