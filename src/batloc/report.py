"""The ``--report DIR`` output: a self-contained HTML page and PNG pictures of a result.

``index.html`` holds an interactive 3D view (scan, rigidly placed reference, deformed model,
support points coloured by displacement with their uncertainty), the timings table and the
quality gates; with a simulated case, each point's error against the truth. PNGs of the same
are written for documents (``overview.png``, ``points.png``).
"""
from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from .io import atomic_path, write_text_atomic
from .result import TIMING_KEYS, LocalizationResult

__all__ = ["write_report"]

_MAX_DRAW = 30000


def _sub(P: np.ndarray | None, n: int = _MAX_DRAW) -> np.ndarray:
    if P is None or len(P) == 0:
        return np.zeros((0, 3))
    step = max(1, len(P) // n)
    return np.asarray(P)[::step]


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
    A, B = P.camera - P.camera.mean(0), P.object - P.object.mean(0)
    U, _, Vt = np.linalg.svd(A.T @ B)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = (U @ D @ Vt).T
    t = P.object.mean(0) - P.camera.mean(0) @ R.T
    return (lambda X: np.asarray(X) @ R.T + t), "object"


def _figure(result: LocalizationResult, err):
    import plotly.graph_objects as go

    ex = result.extras
    to_disp, frame = _display(result)
    fig = go.Figure()
    scan = ex.get("scan").points if ex.get("scan") is not None else None
    for name, P, color, size in (("scan", scan, "#9aa5b1", 1.2),
                                 ("reference (rigid)", ex.get("reference_camera"), "#f4a261", 1.2),
                                 ("deformed model", ex.get("model_deformed"), "#2a9d8f", 2.0)):
        S = to_disp(_sub(P))
        if len(S):
            fig.add_trace(go.Scatter3d(x=S[:, 0], y=S[:, 1], z=S[:, 2], mode="markers", name=name,
                                       marker=dict(size=size, color=color, opacity=0.5)))
    P = result.points
    disp = np.array([p["displacement_mm"] for p in result.quality.get("per_point", [])]) \
        if result.quality.get("per_point") else np.zeros(len(P.ids))
    text = [f"{pid}<br>displacement {disp[i]:.2f} mm<br>sigma {P.sigma_mm[i]:.2f} mm"
            + ("" if err is None else f"<br>error {err[i]:.2f} mm") for i, pid in enumerate(P.ids)]
    C = to_disp(P.camera)
    fig.add_trace(go.Scatter3d(
        x=C[:, 0], y=C[:, 1], z=C[:, 2], mode="markers", name="support points",
        text=text, hoverinfo="text",
        marker=dict(size=4 + 4 * np.clip(P.sigma_mm, 0, 2), color=disp, colorscale="Viridis",
                    colorbar=dict(title="displacement mm"), line=dict(width=0))))
    fig.update_layout(scene=dict(aspectmode="data", xaxis_title=f"x {frame} (mm)", yaxis_title=f"y {frame} (mm)",
                                 zaxis_title=f"z {frame} (mm)"), margin=dict(l=0, r=0, t=30, b=0), height=700,
                      title=f"batloc result: {result.status}, preset {result.preset}")
    return fig, disp


def _table(rows, header) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _pngs(out: Path, result: LocalizationResult, disp: np.ndarray, err):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ex = result.extras
    to_disp, frame = _display(result)
    fig = plt.figure(figsize=(11, 5))
    for k, (elev, azim) in enumerate(((25, -60), (25, 120))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        S = to_disp(_sub(ex["scan"].points if ex.get("scan") is not None else None, 8000))
        if len(S):
            ax.scatter(S[:, 0], S[:, 1], S[:, 2], s=0.3, c="#9aa5b1", alpha=0.4)
        M = to_disp(_sub(ex.get("model_deformed"), 4000))
        if len(M):
            ax.scatter(M[:, 0], M[:, 1], M[:, 2], s=0.5, c="#2a9d8f", alpha=0.5)
        C = to_disp(result.points.camera)
        sc = ax.scatter(C[:, 0], C[:, 1], C[:, 2], s=18, c=disp, cmap="viridis")
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel(f"x {frame}")
        ax.set_ylabel(f"y {frame}")
        ax.set_zlabel(f"z {frame}")
        ax.set_box_aspect(np.ptp(S, axis=0) if len(S) else (1, 1, 1))
    fig.colorbar(sc, ax=fig.axes, shrink=0.6, label="displacement (mm)")
    fig.suptitle(f"scan (grey), deformed model (green), support points — {result.status}")
    with atomic_path(out / "overview.png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(11, 3.8))
    x = np.arange(len(result.points.ids))
    ax.bar(x - 0.2, disp, 0.4, label="displacement (mm)", color="#2a9d8f")
    ax.errorbar(x + 0.2, err if err is not None else np.zeros_like(disp), yerr=result.points.sigma_mm,
                fmt="o", color="#e76f51", ms=3, label=("error vs truth ± sigma (mm)" if err is not None
                                                        else "sigma (mm)"))
    ax.set_xticks(x[:: max(1, len(x) // 30)])
    ax.set_xticklabels([result.points.ids[i] for i in x[:: max(1, len(x) // 30)]], rotation=70, fontsize=7)
    ax.legend()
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
    result = _shown(result)
    err = _errors(result, truth)
    fig, disp = _figure(result, err)
    _pngs(out, result, disp, err)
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
