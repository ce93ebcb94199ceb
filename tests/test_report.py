"""The operator's report (``--report DIR``): points coloured by status where they are drawn, the
failing points ringed, clouds never hiding a point, a legend clear of the colour bar and the
data, in the PNG (pixels and matplotlib's bounding boxes) and in the HTML page (headless Chromium)."""
import numpy as np
import pytest
from _browser import browser_page

from batloc.report import STATUS_COLORS, overview_figure, write_report
from batloc.result import LocalizationResult, LocalizedPoints

DPI = 100


def _apply(T, X):
    return np.asarray(X) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]


@pytest.fixture(scope="module")
def case():
    from batloc.sim import small_case

    return small_case(seed=3, kind="pouch")


def _status(n):
    """A fixed mix: every 5th point from 1 uncertain, every 5th from 3 unseen, the rest ok."""
    return tuple("uncertain" if i % 5 == 1 else "unseen" if i % 5 == 3 else "ok" for i in range(n))


def _result(case, rejected=False):
    """A result built from the twin's truth: points where they truly are, the true deformation as
    the fitted field (nearest CAD vertex's motion), the case's own merged scan."""
    from scipy.spatial import cKDTree

    t = case.truth
    n = len(t.ids)
    T = case.reference_to_camera
    V_rig, V_def = _apply(T, case.reference_mesh[0]), _apply(T, case.deformed_mesh[0])
    tree = cKDTree(V_rig)

    def deform(X):
        return np.asarray(X) + (V_def - V_rig)[tree.query(X)[1]]

    status = _status(n)
    reasons = tuple(() if s == "ok" else (f"{s} (test)",) for s in status)
    pts = LocalizedPoints(t.ids, case.points.xyz, t.camera, np.full(n, 0.3), t.object, t.robot, status, reasons)
    per_point = [{"id": i, "displacement_mm": 1.0} for i in t.ids]
    res = LocalizationResult(
        status="rejected" if rejected else "partial", reasons=("a gate tripped (test)",) if rejected else (),
        preset="B", points=pts.withheld() if rejected else pts, reference_to_camera=T,
        quality={"per_point": per_point}, timings_s={}, parameters={},
        extras={"scan": case.scan, "reference_camera": V_rig, "model_deformed": V_def, "deform": deform,
                "points_estimated": pts})
    return res


def _render(result):
    import io

    import matplotlib.pyplot as plt
    from PIL import Image

    fig, art = overview_figure(result)
    buf = io.BytesIO()
    fig.savefig(buf, dpi=DPI, format="png")
    fig.canvas.draw()
    buf.seek(0)
    img = np.asarray(Image.open(buf).convert("RGB"), float)
    return fig, art, img, plt


def _pixels(fig, ax, X, img):
    """Image (row, col) of display-frame points X (K, 3) in the saved PNG."""
    from mpl_toolkits.mplot3d import proj3d

    x, y, _ = proj3d.proj_transform(X[:, 0], X[:, 1], X[:, 2], ax.get_proj())
    d = ax.transData.transform(np.c_[x, y])
    return img.shape[0] - d[:, 1], d[:, 0]


def _rgb(hex_color):
    return np.array([int(hex_color[i:i + 2], 16) for i in (1, 3, 5)], float)


def _colour_at(img, r, c, color, tol=40.0, half=1):
    r, c = int(round(r)), int(round(c))
    patch = img[max(r - half, 0):r + half + 1, max(c - half, 0):c + half + 1]
    return bool((np.abs(patch - color).max(axis=-1) < tol).any())


def _ring_dark(img, r, c, radius_px):
    """Share of 24 directions in which a dark pixel lies at the ring's radius around (r, c)."""
    hits = 0
    for a in np.linspace(0, 2 * np.pi, 24, endpoint=False):
        rr, cc = r + radius_px * np.sin(a), c + radius_px * np.cos(a)
        patch = img[int(rr) - 1:int(rr) + 2, int(cc) - 1:int(cc) + 2]
        hits += bool(len(patch) and (patch.max(axis=-1) < 45).any())
    return hits / 24


def _check_points(fig, art, img, expect):
    """Each class's colour is where its points are drawn (>= 90 % of them in each view: a few may
    sit under a neighbour), and each not-ok point has its ring."""
    sigma = np.full(len(art["classes"]), 0.3)
    ring_px = np.sqrt((22 + 18 * sigma) * 3.5) / 2 * DPI / 72  # marker area is in points^2
    for ax in art["axes"]:
        r, c = _pixels(fig, ax, art["points"], img)
        for cls in expect:
            m = np.flatnonzero(art["classes"] == cls)
            assert len(m), cls
            hit = np.mean([_colour_at(img, r[i], c[i], _rgb(STATUS_COLORS[cls])) for i in m])
            assert hit >= 0.9, f"{cls}: only {hit:.0%} of its points show its colour"
        f = art["failing"]
        rings = np.array([_ring_dark(img, r[i], c[i], ring_px[i]) for i in range(len(f))])
        assert np.mean(rings[f] >= 0.9) >= 0.85, f"failing points without a ring: {np.round(rings[f], 2)}"
        # ok points sit among ringed neighbours and their labels, but have no ring of their own
        assert np.median(rings[~f]) < 0.8, f"ok points ringed too: {np.round(rings[~f], 2)}"


def test_overview_colours_points_by_status_on_top_of_the_clouds(case):
    res = _result(case)
    fig, art, img, plt = _render(res)
    try:
        assert list(art["classes"]) == list(_status(len(res.points.ids)))
        _check_points(fig, art, img, ("ok", "uncertain", "unseen"))
    finally:
        plt.close(fig)


def test_overview_legend_clear_of_colour_bar_and_views(case):
    fig, art, img, plt = _render(_result(case))
    try:
        rend = fig.canvas.get_renderer()
        leg = art["legend"].get_window_extent(rend)
        assert art["colorbar"] is not None
        bar = art["colorbar"].ax.get_tightbbox(rend)  # bar, ticks and label
        assert not leg.overlaps(bar), (leg, bar)
        for ax in art["axes"]:
            assert not leg.overlaps(ax.get_window_extent(rend)), "the legend covers a 3D view"
            assert not bar.overlaps(ax.get_window_extent(rend)), "the colour bar covers a 3D view"
            for lab in (ax.xaxis.label, ax.yaxis.label, ax.zaxis.label):
                assert not bar.overlaps(lab.get_window_extent(rend)), f"the colour bar covers {lab.get_text()!r}"
        W, H = fig.canvas.get_width_height()
        assert leg.x0 >= 0 and leg.y0 >= 0 and leg.x1 <= W and leg.y1 <= H, "the legend leaves the picture"
        labels = [t.get_text() for t in art["legend"].get_texts()]
        assert any(l.startswith("uncertain") for l in labels) and any(l.startswith("unseen") for l in labels)
    finally:
        plt.close(fig)


def test_rejected_overview_marks_failing_points_and_withholds_the_rest(case):
    res = _result(case, rejected=True)
    assert res.points.camera is None
    fig, art, img, plt = _render(res)
    try:
        status = np.array(_status(len(res.points.ids)))
        assert (art["classes"][status == "ok"] == "withheld").all()
        assert (art["classes"][status != "ok"] == status[status != "ok"]).all()
        assert (art["failing"] == (status != "ok")).all()
        _check_points(fig, art, img, ("withheld", "uncertain", "unseen"))
        ids = {t.get_text().strip() for ax in art["axes"] for t in ax.texts}
        assert ids == {res.points.ids[i] for i in np.flatnonzero(status != "ok")}
    finally:
        plt.close(fig)


_BOXES_JS = """() => {
    const r = e => { const b = e.getBoundingClientRect(); return [b.left, b.top, b.right, b.bottom]; };
    const gd = document.querySelector('.js-plotly-plot');
    const s = gd._fullLayout._size, g = gd.getBoundingClientRect();
    return {legend: r(gd.querySelector('.legend')), colorbar: r(gd.querySelector('.colorbar')),
            scene: [g.left + s.l, g.top + s.t, g.left + s.l + s.w, g.top + s.t + s.h],
            items: Array.from(gd.querySelectorAll('.legend .legendtext')).map(e => e.textContent)};
}"""


def test_report_page_in_headless_browser(case, tmp_path):
    """The HTML report as Chromium draws it: the legend clear of the colour bar and the 3D scene,
    each status's swatch in the legend, the failing points' ids in the scene's labels."""
    from PIL import Image

    res = _result(case)
    page_path = write_report(tmp_path / "report", res)
    assert {p.name for p in (tmp_path / "report").iterdir()} == {"index.html", "overview.png", "points.png"}
    with browser_page(1300, 900) as (page, errors):
        page.goto(page_path.resolve().as_uri(), timeout=30_000)
        page.wait_for_selector(".js-plotly-plot .legend", timeout=20_000)
        page.wait_for_selector(".js-plotly-plot .colorbar", timeout=20_000)
        boxes = page.evaluate(_BOXES_JS)
        shot = tmp_path / "legend.png"
        lb = boxes["legend"]
        page.screenshot(path=str(shot), clip=dict(x=lb[0], y=lb[1], width=lb[2] - lb[0], height=lb[3] - lb[1]))
    assert not errors, errors

    def overlap(a, b):
        return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]

    assert not overlap(boxes["legend"], boxes["colorbar"]), boxes
    assert not overlap(boxes["legend"], boxes["scene"]), boxes
    assert not overlap(boxes["colorbar"], boxes["scene"]), boxes
    items = boxes["items"]
    for cls in ("ok", "uncertain", "unseen"):
        assert any(t.startswith(cls) for t in items), items
    img = np.asarray(Image.open(shot).convert("RGB"), float)
    for cls in ("ok", "uncertain", "unseen"):
        near = (np.abs(img - _rgb(STATUS_COLORS[cls])).max(axis=-1) < 40).sum()
        assert near >= 10, f"no {cls} swatch in the legend as drawn ({near} pixels)"
    html = page_path.read_text()
    for i in np.flatnonzero(np.array(_status(len(res.points.ids))) != "ok"):
        assert f'"{res.points.ids[i]}"' in html
