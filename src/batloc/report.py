"""The ``--report DIR`` output: a self-contained HTML page and PNG pictures of a result.

``index.html`` holds an interactive 3D view, the timings table and the quality gates; with a
simulated case, each point's error against the truth. PNGs of the same are written for
documents (``overview.png``, ``points.png``).

What an operator reads at a glance (``docs/pipeline.md``, Outputs):

- the support points coloured by status (:data:`STATUS_COLORS`: ``ok`` green, ``uncertain``
  orange, ``unseen`` red; in a rejected result the points whose own checks passed are
  ``withheld``, purple), sized by their sigma;
- every point that is not ``ok`` ringed in black with its id beside it;
- the scan (light grey) and the deformed model (coloured by how far the fitted deformation
  moved it, with its colour bar) drawn first, smaller and lighter, so they never hide a point;
- the legend in its own strip under the views, clear of the colour bar and the data.
"""
from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from .io import atomic_path, write_text_atomic
from .result import TIMING_KEYS, LocalizationResult
from .transforms import apply, kabsch

__all__ = ["write_report", "overview_figure", "point_classes", "STATUS_COLORS"]

_MAX_DRAW = 30000

#: Colour of each support point's class in the pictures (``withheld``: a rejected result's
#: points whose own checks passed).
STATUS_COLORS = {"ok": "#1a9641", "uncertain": "#f28e00", "unseen": "#d7191c", "withheld": "#7b3294"}
_SCAN_COLOR = "#c3c9d1"
_MODEL_CMAP = "Blues"
_RING_COLOR = "#000000"
_MAX_LABELS = 60  # ids written beside at most this many failing points (the table lists all)
#: Drawing order: the points that need attention last, on top of their neighbours.
_DRAW_ORDER = ("withheld", "ok", "uncertain", "unseen")


def _sub(P: np.ndarray | None, n: int = _MAX_DRAW) -> np.ndarray:
    if P is None or len(P) == 0:
        return np.zeros((0, 3))
    step = max(1, len(P) // n)
    return np.asarray(P)[::step]


def point_classes(result: LocalizationResult, withheld: bool) -> tuple[np.ndarray, np.ndarray]:
    """Each support point's class for the pictures, and which points failed their own checks.

    Parameters
    ----------
    result : LocalizationResult
    withheld : bool
        The result was rejected (its coordinates withheld from the robot).

    Returns
    -------
    classes : ndarray of str, shape (K,)
        ``ok``, ``uncertain`` or ``unseen``; ``withheld`` for a rejected result's points whose
        own checks passed.
    failing : ndarray of bool, shape (K,)
        The point is not ``ok`` (ringed and labelled in the pictures).
    """
    n = len(result.points.ids)
    status = np.array(result.points.status if result.points.status else ("ok",) * n, dtype=object)
    failing = status != "ok"
    classes = status.copy()
    if withheld:
        classes[~failing] = "withheld"
    return classes.astype(str), failing


def _model_cloud(result: LocalizationResult, n: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The deformed model to draw (camera frame, (m, 3)) and how far the fitted deformation moved
    each of its points (mm, (m,)), or None when the result has no deformation (rigid stages)."""
    ex = result.extras
    deform, rigid = ex.get("deform"), ex.get("reference_camera")
    if deform is not None and rigid is not None and len(rigid):
        X = _sub(rigid, n)
        Y = np.asarray(deform(X), float)
        return Y, np.linalg.norm(Y - X, axis=1)
    return _sub(ex.get("model_deformed"), n), None


def _errors(result: LocalizationResult, truth) -> np.ndarray | None:
    if truth is None:
        return None
    from .evaluate import point_errors

    frame = "robot" if result.points.robot is not None and "robot" in truth.frames else "camera"
    return point_errors(result, truth, frame).errors_mm


def _display(result: LocalizationResult):
    """Map camera-frame points into the object frame (z up) when the result has it, for pictures
    a person reads with the module standing upright; else the camera frame."""
    P = result.points
    if P.object is None or len(P.ids) < 3:
        return (lambda X: X), "camera"
    T_camera_to_object = kabsch(P.camera, P.object)
    return (lambda X: apply(T_camera_to_object, X)), "object"


def _hover(result: LocalizationResult, disp, err, classes) -> list[str]:
    P = result.points
    return [f"{pid} ({classes[i]})<br>displacement {disp[i]:.2f} mm<br>sigma {P.sigma_mm[i]:.2f} mm"
            + ("" if err is None else f"<br>error {err[i]:.2f} mm")
            + ("".join(f"<br>{html.escape(r)}" for r in P.reasons[i]) if P.reasons else "")
            for i, pid in enumerate(P.ids)]


def _figure(result: LocalizationResult, err, classes, failing):
    """The interactive 3D view: clouds first (small, light), points by status on top, the
    failing points ringed with their ids; legend in a strip under the scene, colour bar at the
    right."""
    import plotly.graph_objects as go

    ex = result.extras
    to_disp, frame = _display(result)
    fig = go.Figure()
    S = to_disp(_sub(ex["scan"].points if ex.get("scan") is not None else None))
    if len(S):
        fig.add_trace(go.Scatter3d(x=S[:, 0], y=S[:, 1], z=S[:, 2], mode="markers", name="scan",
                                   hoverinfo="skip", marker=dict(size=1, color=_SCAN_COLOR, opacity=0.35)))
    M, mdisp = _model_cloud(result, _MAX_DRAW // 5)
    M = to_disp(M)
    if len(M):
        marker = dict(size=1, opacity=0.25, color="#7fa7c9")
        if mdisp is not None:
            marker.update(color=mdisp, colorscale=_MODEL_CMAP, cmin=0.0,
                          colorbar=dict(title=dict(text="model moved (mm)", side="right"), x=1.0, xanchor="left",
                                        y=0.5, len=0.7, thickness=14))
        fig.add_trace(go.Scatter3d(x=M[:, 0], y=M[:, 1], z=M[:, 2], mode="markers", name="deformed model",
                                   hoverinfo="skip", marker=marker))
    P = result.points
    disp = np.array([p["displacement_mm"] for p in result.quality.get("per_point", [])]) \
        if result.quality.get("per_point") else np.zeros(len(P.ids))
    text = np.array(_hover(result, disp, err, classes), dtype=object)
    C = to_disp(P.camera)
    size = 8 + 4 * np.clip(P.sigma_mm, 0, 2)
    for cls in _DRAW_ORDER:
        m = classes == cls
        if m.any():
            fig.add_trace(go.Scatter3d(
                x=C[m, 0], y=C[m, 1], z=C[m, 2], mode="markers", name=f"{cls} ({int(m.sum())})",
                text=list(text[m]), hoverinfo="text",
                marker=dict(size=size[m], color=STATUS_COLORS[cls], opacity=1.0,
                            line=dict(width=0.5, color="#333333"))))
    if failing.any():
        F = C[failing]
        fig.add_trace(go.Scatter3d(
            x=F[:, 0], y=F[:, 1], z=F[:, 2], mode="markers+text", name="not ok: ringed, with id",
            text=[P.ids[i] for i in np.flatnonzero(failing)], textposition="top right",
            textfont=dict(size=11, color=_RING_COLOR), hoverinfo="skip",
            marker=dict(size=size[failing] + 8, symbol="circle-open", color=_RING_COLOR, line=dict(width=2))))
    fig.update_layout(scene=dict(aspectmode="data", xaxis_title=f"x {frame} (mm)", yaxis_title=f"y {frame} (mm)",
                                 zaxis_title=f"z {frame} (mm)"),
                      margin=dict(l=0, r=70, t=40, b=70), height=720,
                      legend=dict(orientation="h", x=0.0, xanchor="left", y=0.0, yanchor="top",
                                  itemsizing="constant", bgcolor="rgba(255,255,255,0.9)"),
                      title=f"batloc result: {result.status}, preset {result.preset}")
    return fig, disp


def _table(rows, header) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _legend_handles(classes, failing, has_model: bool):
    from matplotlib.lines import Line2D

    h = [Line2D([], [], ls="", marker="o", ms=7, mfc=c, mec="#333333", mew=0.4,
                label=f"{k} ({int((classes == k).sum())})")
         for k, c in STATUS_COLORS.items() if (classes == k).any()]
    if failing.any():
        h.append(Line2D([], [], ls="", marker="o", ms=11, mfc="none", mec=_RING_COLOR, mew=1.3,
                        label="not ok: ringed, id"))
    h.append(Line2D([], [], ls="", marker="o", ms=4, mfc=_SCAN_COLOR, mec="none", label="scan"))
    if has_model:
        h.append(Line2D([], [], ls="", marker="o", ms=4, mfc="#6baed6", mec="none", label="deformed model"))
    return h


def overview_figure(result: LocalizationResult):
    """The overview picture (``overview.png``): two 3D views of the scan, the deformed model and
    the support points by status.

    Draw order is fixed (``computed_zorder`` off): scan, model, points, rings, ids, so a cloud
    never hides a point. The legend sits in a strip under the views; the colour bar (how far the
    deformation moved the model, mm) at the right.

    Parameters
    ----------
    result : LocalizationResult
        A rejected one is drawn from its withheld estimates (``extras["points_estimated"]``).

    Returns
    -------
    fig : matplotlib.figure.Figure
    artists : dict
        ``legend``, ``colorbar`` (None without a deformation), ``axes`` (the two 3D axes),
        ``points`` (display-frame support points, (K, 3), NaN where unknown), ``classes`` (K,)
        and ``failing`` (K,) as :func:`point_classes`.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    withheld = result.points.camera is None
    result = _shown(result)
    classes, failing = point_classes(result, withheld)
    ex = result.extras
    to_disp, frame = _display(result)
    S = to_disp(_sub(ex["scan"].points if ex.get("scan") is not None else None, 8000))
    M, mdisp = _model_cloud(result, 4000)
    M = to_disp(M)
    C = to_disp(result.points.camera)
    size = 22 + 18 * np.clip(result.points.sigma_mm, 0, 2)
    fig = plt.figure(figsize=(12, 5.8))
    axes, model_sc = [], None
    for k, (elev, azim) in enumerate(((25, -60), (25, 120))):
        ax = fig.add_axes((0.0 + 0.42 * k, 0.14, 0.41, 0.78), projection="3d", computed_zorder=False)
        if len(S):
            ax.scatter(S[:, 0], S[:, 1], S[:, 2], s=0.3, c=_SCAN_COLOR, alpha=0.35, depthshade=False, zorder=1)
        if len(M):
            kw = dict(c=mdisp, cmap=_MODEL_CMAP, vmin=0.0) if mdisp is not None else dict(c="#6baed6")
            model_sc = ax.scatter(M[:, 0], M[:, 1], M[:, 2], s=0.3, alpha=0.35, depthshade=False, zorder=2, **kw)
        for cls in _DRAW_ORDER:
            m = classes == cls
            if m.any():
                ax.scatter(C[m, 0], C[m, 1], C[m, 2], s=size[m], c=STATUS_COLORS[cls], edgecolors="#333333",
                           linewidths=0.4, depthshade=False, zorder=3)
        if failing.any():
            F = C[failing]
            ax.scatter(F[:, 0], F[:, 1], F[:, 2], s=size[failing] * 3.5, facecolors="none", edgecolors=_RING_COLOR,
                       linewidths=1.3, depthshade=False, zorder=4)
            for i in np.flatnonzero(failing)[:_MAX_LABELS]:
                ax.text(C[i, 0], C[i, 1], C[i, 2], f"   {result.points.ids[i]}", fontsize=7, color=_RING_COLOR,
                        zorder=5)
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel(f"x {frame}")
        ax.set_ylabel(f"y {frame}")
        ax.set_zlabel(f"z {frame}")
        box = S if len(S) else C[np.isfinite(C).all(1)]
        ax.set_box_aspect(np.maximum(np.ptp(box, axis=0), 1e-3) if len(box) else (1, 1, 1))
        axes.append(ax)
    cbar = None
    if mdisp is not None and model_sc is not None:
        cbar = fig.colorbar(model_sc, cax=fig.add_axes((0.905, 0.22, 0.014, 0.6)))
        cbar.set_label("model moved by the deformation (mm)")
        cbar.solids.set_alpha(1.0)
    legend = fig.legend(handles=_legend_handles(classes, failing, len(M) > 0), loc="lower center",
                        bbox_to_anchor=(0.44, 0.01), ncol=8, fontsize=9, frameon=True)
    state = result.status + (" (coordinates withheld)" if withheld else "")
    fig.suptitle(f"{state}: support points by status; scan grey, deformed model blue", fontsize=11)
    return fig, dict(legend=legend, colorbar=cbar, axes=axes, points=C, classes=classes, failing=failing)


def _pngs(out: Path, result: LocalizationResult, disp: np.ndarray, err, classes):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, _ = overview_figure(result)
    with atomic_path(out / "overview.png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(11, 3.8))
    P = _shown(result).points
    x = np.arange(len(P.ids))
    ax.bar(x - 0.2, disp, 0.4, label="displacement (mm)", color=[STATUS_COLORS[c] for c in classes])
    ax.errorbar(x + 0.2, err if err is not None else np.zeros_like(disp), yerr=P.sigma_mm,
                fmt="o", color="#444444", ms=3, label=("error vs truth ± sigma (mm)" if err is not None
                                                        else "sigma (mm)"))
    ax.set_xticks(x[:: max(1, len(x) // 30)])
    ax.set_xticklabels([P.ids[i] for i in x[:: max(1, len(x) // 30)]], rotation=70, fontsize=7)
    ax.legend(loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize=8, title="bars coloured by status")
    ax.set_ylabel("mm")
    fig.tight_layout()
    with atomic_path(out / "points.png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


def _b64(path: Path) -> str:
    import base64

    return base64.b64encode(path.read_bytes()).decode("ascii")


def _shown(result: LocalizationResult) -> LocalizationResult:
    """The result with its points' estimates for drawing: a rejected result withholds them from
    the robot, but a person diagnosing the refusal wants to see where they came out."""
    import dataclasses

    if result.points.camera is not None:
        return result
    est = result.extras.get("points_estimated")
    if est is None or est.camera is None:
        n = len(result.points.ids)
        est = dataclasses.replace(result.points, camera=np.full((n, 3), np.nan))
    return dataclasses.replace(result, points=est)


def write_report(folder: str | Path, result: LocalizationResult, truth=None) -> Path:
    """Write ``index.html``, ``overview.png`` and ``points.png`` into ``folder``; returns the HTML path."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    withheld = result.points.camera is None  # a rejected result: the report shows the estimates, marked
    original, result = result, _shown(result)
    classes, failing = point_classes(result, withheld)
    err = _errors(result, truth)
    fig, disp = _figure(result, err, classes, failing)
    _pngs(out, original, disp, err, classes)
    plot = fig.to_html(full_html=False, include_plotlyjs=True)
    timing_rows = [[k, f"{result.timings_s.get(k, 0.0):.3f}"] for k in TIMING_KEYS]
    gate_rows = [[k, v.get("value"), v.get("limit"), "ok" if v.get("ok") else "TRIPPED"]
                 for k, v in result.quality.get("gates", {}).items()]
    P = result.points
    pt_rows = []
    for i, pid in enumerate(P.ids):
        st = P.status[i] if P.status else ""
        why = "; ".join(P.reasons[i]) if P.reasons else ""
        row = [pid, st + (" (withheld: rejected)" if withheld else ""), why, f"{disp[i]:.2f}", f"{P.sigma_mm[i]:.2f}"]
        if err is not None:
            row.append(f"{err[i]:.2f}")
        if not withheld and P.robot is not None:
            row.append(", ".join(f"{v:.2f}" for v in P.robot[i]))
        pt_rows.append(row)
    pt_header = ["id", "status", "why not ok", "displacement mm", "sigma mm"] \
        + (["error vs truth mm"] if err is not None else []) + (["robot xyz mm"] if not withheld and P.robot is not None
                                                                else [])
    summary = ""
    if err is not None:
        summary = (f"<p><b>Accuracy against truth</b>: median {np.median(err):.2f} mm, "
                   f"P95 {np.percentile(err, 95):.2f} mm, max {np.max(err):.2f} mm over {len(err)} points.</p>")
    reasons = "".join(f"<li>{html.escape(r)}</li>" for r in result.reasons)
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>batloc report</title>
<style>body{{font-family:sans-serif;margin:1.5em;max-width:1200px}} table{{border-collapse:collapse;margin:.5em 0}}
td,th{{border:1px solid #ccc;padding:2px 8px;text-align:right}} .rej{{color:#b00}} .ok{{color:#070}}</style></head>
<body><h1>batloc localization — <span class="{'ok' if result.ok else 'rej'}">{result.status}</span></h1>
<p>preset {html.escape(str(result.preset))}, {len(P.ids)} support points, table angle {result.table_angle_deg} deg</p>
{('<ul class="rej">' + reasons + '</ul>') if reasons else ''}
{summary}
{plot}
<h2>Timings (s)</h2>{_table(timing_rows, ['stage', 's'])}
<h2>Quality gates</h2>{_table(gate_rows, ['gate', 'value', 'limit', 'state'])}
<h2>Support points</h2>{_table(pt_rows, pt_header)}
<p><img src="data:image/png;base64,{_b64(out / 'overview.png')}" width="100%">
<img src="data:image/png;base64,{_b64(out / 'points.png')}" width="100%"></p>
</body></html>"""
    write_text_atomic(out / "index.html", page)
    return out / "index.html"
