"""The cell service driven through real clients (httpx, asyncua, headless Chromium) on 127.0.0.1.

One small twin case (batloc.sim.small_case, stride 8) serves every test: its module type is
prepared once per session; every wait is bounded.
"""
from __future__ import annotations

import asyncio
import json
import time

import httpx  # the [serve] extra (scripts/setup.sh installs it)
import numpy as np
import pytest

from batloc import io
from batloc.service import Service, ServiceLimits
from batloc.service.run import ServiceThread

TIMEOUT = 60.0


class _Clock:
    """A monotonic clock the tests can move forward (to expire jobs)."""

    def __init__(self):
        self.offset = 0.0

    def __call__(self):
        return time.monotonic() + self.offset


@pytest.fixture(scope="module")
def case_files(tmp_path_factory):
    from batloc.sim import small_case

    case = small_case(0, stride=8)
    d = tmp_path_factory.mktemp("twin")
    io.write_mesh(d / "reference.ply", *case.reference_mesh)
    io.write_points(d / "points.csv", case.points)
    views = []
    for i, (a, cloud) in enumerate(case.views):
        io.write_cloud(d / f"view_{i:02d}.ply", cloud)
        views.append((a, (d / f"view_{i:02d}.ply").read_bytes()))
    calib = {"units": "mm", "object_to_camera": case.calibration.object_to_camera.tolist(),
             "camera_to_robot": case.calibration.camera_to_robot.tolist()}
    return {"dir": d, "case": case, "views": views, "calibration": calib,
            "reference": (d / "reference.ply").read_bytes(), "points": (d / "points.csv").read_bytes()}


@pytest.fixture(scope="module")
def served(tmp_path_factory, case_files):
    clock = _Clock()
    svc = Service(tmp_path_factory.mktemp("state"), ServiceLimits(job_ttl_s=30.0), clock=clock)
    svc.warm_up()
    st = ServiceThread(svc, opcua=True)
    client = httpx.Client(base_url=st.endpoints.http_url, timeout=TIMEOUT)
    # the twin's module is nearly symmetric upside down: the cell says how it stands (tests/_upright.py)
    r = client.put("/v1/modules/twin", files={"reference": ("reference.ply", case_files["reference"]),
                                              "points": ("points.csv", case_files["points"])},
                   data={"reference_up": "0,0,1"})
    assert r.status_code == 201, r.text
    assert r.json()["support_points"] == len(case_files["case"].points)
    yield {"svc": svc, "st": st, "client": client, "clock": clock}
    client.close()
    st.stop()


def _job(client, calibration, module="twin", **extra):
    r = client.post("/v1/jobs", json={"module": module, "calibration": calibration, "preset": "B",
                                      "table_angle_deg": 0, **extra})
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.fixture(scope="module")
def finished_job(served, case_files):
    """A whole job over HTTP in exact mode: views one by one, then finish."""
    c = served["client"]
    jid = _job(c, case_files["calibration"], mode="exact")
    for a, data in case_files["views"]:
        r = c.put(f"/v1/jobs/{jid}/views/{a:g}", content=data, headers={"content-type": "application/octet-stream"})
        assert r.status_code == 202, r.text
        assert c.get(f"/v1/jobs/{jid}").json()["state"] == "open"
    t0 = time.perf_counter()
    r = c.post(f"/v1/jobs/{jid}/finish")
    return {"id": jid, "response": r, "latency_s": time.perf_counter() - t0}


def test_http_job_end_to_end_equals_localize(finished_job, case_files, served):
    from batloc.pipeline import localize
    from batloc.reference import build_reference

    r = finished_job["response"]
    assert r.status_code == 200, r.text
    res = r.json()
    case = case_files["case"]
    assert res["status"] in ("ok", "partial")
    assert [p["id"] for p in res["points"]] == list(case.points.ids)
    got = np.array([p["robot"] for p in res["points"]])
    err = np.linalg.norm(got - case.truth.robot, axis=1)
    assert np.median(err) < 1.0, f"median robot-frame error {np.median(err):.2f} mm"
    # the same data through the library, views read back from the very bytes that were sent
    views = [(a, io.read_cloud(case_files["dir"] / f"view_{i:02d}.ply")) for i, (a, _) in enumerate(case.views)]
    from _upright import upright

    cfg = upright("B")
    ref = build_reference(io.read_mesh(case_files["dir"] / "reference.ply"),  # the service's cache: same key
                          cfg.reference, cache_dir=served["svc"].modules.cache_dir)
    (case_files["dir"] / "calibration.json").write_text(json.dumps(case_files["calibration"]))
    direct = localize(ref, io.read_points(case_files["dir"] / "points.csv"), views=views,
                      calibration=io.read_calibration(case_files["dir"] / "calibration.json"), config=cfg).to_dict()
    want = np.array([p["robot"] for p in direct["points"]])
    assert np.abs(got - want).max() < 1e-6


#: The streaming result against the exact one on this twin case (the speculation on 7 views,
#: refined from there when the 8th lands): 0.57 mm at most, median 0.5 mm, measured on this
#: code (docs/service.md, "Two modes"); the exact pipeline's own spread over its subsampling
#: seed is 0.65 mm at most on the same case.
STREAMING_TOLERANCE_MM = 1.0


def _borderline(a: dict, b: dict, gates) -> bool:
    """Two verdicts on one point that a sub-millimetre move may flip: the point not ok is one scan
    point short of the seen gate, or within 0.05 mm of the uncertainty gate."""
    import re

    for p in (a, b):
        for why in p["reasons"]:
            m = re.search(r"(\d+) scan points within", why)
            if m and int(m.group(1)) < gates.min_seen_points - 1:
                return False
        if p["status"] == "uncertain" and p["sigma_mm"] > gates.max_sigma_mm + 0.05:
            return False
    return a["status"] != "ok" or b["status"] != "ok"


def test_streaming_job_refines_the_speculation_and_agrees_with_exact(served, case_files, finished_job):
    """Streaming mode: once all views but the last are in, the pipeline runs on them while the
    table turns; the last view refines that. The result stays within STREAMING_TOLERANCE_MM of
    the exact mode's, with the same verdict wherever the exact one is not borderline."""
    from batloc.config import get_preset

    c = served["client"]
    jid = _job(c, case_files["calibration"], mode="streaming")
    assert c.get(f"/v1/jobs/{jid}").json()["mode"] == "streaming"
    for a, data in case_files["views"][:-1]:
        assert c.put(f"/v1/jobs/{jid}/views/{a:g}", content=data).status_code == 202
    for _ in range(600):  # bounded: 120 s (the speculation is one whole localization on 7 views)
        spec = c.get(f"/v1/jobs/{jid}").json()["speculation"]
        if spec["state"] not in ("queued", "running"):
            break
        time.sleep(0.2)
    assert spec["state"] == "done" and spec["views"] == 7
    a, data = case_files["views"][-1]
    assert c.put(f"/v1/jobs/{jid}/views/{a:g}", content=data).status_code == 202
    r = c.post(f"/v1/jobs/{jid}/finish")
    assert r.status_code == 200, r.text
    res = r.json()
    job = c.get(f"/v1/jobs/{jid}").json()
    assert job["speculation"]["used"] == "warm_start"
    warm = res["quality"]["warm_start"]
    assert warm["kept"] and warm["views_before"] == 7 and warm["rigid_fitness"] >= warm["rigid_fitness_before"] - 0.01
    exact = finished_job["response"].json()
    assert res["status"] != "rejected" and exact["status"] != "rejected"
    got = np.array([p["robot"] for p in res["points"]])
    want = np.array([p["robot"] for p in exact["points"]])
    diff = np.linalg.norm(got - want, axis=1)
    assert diff.max() < STREAMING_TOLERANCE_MM, f"streaming {diff.max():.2f} mm from exact"
    assert diff.max() > 1e-6  # it did refine on its own path (not the exact run under another name)
    gates = get_preset("B").gates
    for p, q in zip(res["points"], exact["points"]):
        assert p["status"] == q["status"] or _borderline(p, q, gates), (p["id"], p["status"], q["status"])
    err = np.linalg.norm(got - case_files["case"].truth.robot, axis=1)
    assert np.median(err) < 1.0


def test_job_mode_and_views_checked(served, case_files):
    c = served["client"]
    for body, word in (({"mode": "fast"}, "mode"), ({"views": 0}, "views"), ({"views": 2.5}, "views"),
                       ({"views": True}, "views")):
        r = c.post("/v1/jobs", json={"module": "twin", "calibration": case_files["calibration"], **body})
        assert r.status_code == 400 and word in r.json()["error"], r.text
    jid = _job(c, case_files["calibration"], mode="exact", views=4)
    j = c.get(f"/v1/jobs/{jid}").json()
    assert j["mode"] == "exact" and j["expected_views"] == 4 and "speculation" not in j


def test_job_state_and_listing(served, finished_job):
    c = served["client"]
    j = c.get(f"/v1/jobs/{finished_job['id']}").json()
    assert j["state"] == "done" and j["result"]["points"]
    assert j["timings_s"]["finish_to_result"] > 0
    listed = c.get("/v1/jobs").json()["jobs"]
    assert any(x["id"] == finished_job["id"] and x["state"] == "done" for x in listed)
    scene = c.get(f"/v1/jobs/{finished_job['id']}/scene").json()
    assert len(scene["scan"]) > 1000 and len(scene["model"]) > 1000
    assert len(scene["points"]) == len(j["result"]["points"])


def test_duplicate_angle_conflict(served, case_files):
    c = served["client"]
    jid = _job(c, case_files["calibration"])
    a, data = case_files["views"][1]
    assert c.put(f"/v1/jobs/{jid}/views/{a:g}", content=data).status_code == 202
    r = c.put(f"/v1/jobs/{jid}/views/{a + 360:g}", content=data)  # the same table angle
    assert r.status_code == 409 and "already has a view" in r.json()["error"]


@pytest.mark.parametrize("kind", ["garbage", "truncated", "empty"])
def test_bad_ply_refused_service_keeps_serving(served, case_files, kind):
    c = served["client"]
    jid = _job(c, case_files["calibration"])
    good = case_files["views"][0][1]
    body = {"garbage": b"\x00\x13not a ply at all" * 50, "truncated": good[: len(good) // 2], "empty": b""}[kind]
    r = c.put(f"/v1/jobs/{jid}/views/0", content=body)
    assert r.status_code in (400, 422), r.text
    err = r.json()["error"]
    assert isinstance(err, str) and "\n" not in err and "Traceback" not in err and "/tmp" not in err
    # the job is still open and takes the good capture at the same angle
    assert c.put(f"/v1/jobs/{jid}/views/0", content=good).status_code == 202
    assert c.get("/v1/status").status_code == 200


def test_unknown_module_and_job(served, case_files):
    c = served["client"]
    r = c.post("/v1/jobs", json={"module": "nope", "calibration": case_files["calibration"]})
    assert r.status_code == 404 and "nope" in r.json()["error"]
    assert c.get("/v1/jobs/0123456789abcdef").status_code == 404
    assert c.put("/v1/jobs/0123456789abcdef/views/0", content=b"x").status_code == 404
    assert c.put("/v1/modules/..%2Fetc", files={"reference": ("r.stl", b"x"), "points": ("p.csv", b"x")}) \
        .status_code in (400, 404)
    r = c.post("/v1/jobs", content=b"{not json")
    assert r.status_code == 400 and "JSON" in r.json()["error"]
    r = c.put("/v1/modules/bad", files={"reference": ("r.stl", b"solid x\nendsolid x\n"),
                                         "points": ("p.csv", case_files["points"])})
    assert r.status_code == 422 and "reference" in r.json()["error"]


def test_expired_job(served, case_files):
    c, clock = served["client"], served["clock"]
    jid = _job(c, case_files["calibration"])
    clock.offset += served["svc"].limits.job_ttl_s + 1.0
    r = c.put(f"/v1/jobs/{jid}/views/0", content=case_files["views"][0][1])
    assert r.status_code == 410 and "expired" in r.json()["error"]
    j = c.get(f"/v1/jobs/{jid}").json()
    assert j["state"] == "failed" and "expired" in j["error"]
    assert c.post(f"/v1/jobs/{jid}/finish").status_code == 410


class _SlowFake:
    """Stands in for the localization: waits, then returns a minimal result object."""

    def __init__(self, delay_s=0.0, fail=False):
        self.delay_s, self.fail = delay_s, fail

    def __call__(self, ref, points, views, calib, cfg, angle, merger=None, fixture=None):
        time.sleep(self.delay_s)
        if self.fail:
            raise RuntimeError("simulated crash in the worker")

        class R:
            extras = {}

            def to_dict(self_inner):
                return {"schema": "test", "status": "ok", "reasons": [], "points": [], "timings_s": {}}
        return R()


def test_worker_crash_fails_job_service_alive(served, case_files, monkeypatch):
    c = served["client"]
    monkeypatch.setattr(served["svc"], "_localize", _SlowFake(fail=True))
    jid = _job(c, case_files["calibration"])
    assert c.put(f"/v1/jobs/{jid}/views/0", content=case_files["views"][0][1]).status_code == 202
    r = c.post(f"/v1/jobs/{jid}/finish")
    assert r.status_code == 500 and "simulated crash" in r.json()["error"] and "Traceback" not in r.text
    assert c.get(f"/v1/jobs/{jid}").json()["state"] == "failed"
    monkeypatch.setattr(served["svc"], "_localize", _SlowFake())
    jid2 = _job(c, case_files["calibration"])
    c.put(f"/v1/jobs/{jid2}/views/0", content=case_files["views"][0][1])
    assert c.post(f"/v1/jobs/{jid2}/finish").json()["status"] == "ok"


def test_client_disconnect_mid_job(served, case_files, monkeypatch):
    c = served["client"]
    monkeypatch.setattr(served["svc"], "_localize", _SlowFake(delay_s=1.0))
    jid = _job(c, case_files["calibration"])
    c.put(f"/v1/jobs/{jid}/views/0", content=case_files["views"][0][1])
    with pytest.raises(httpx.ReadTimeout):
        c.post(f"/v1/jobs/{jid}/finish", timeout=0.2)
    for _ in range(100):  # bounded: 10 s
        state = c.get(f"/v1/jobs/{jid}").json()["state"]
        if state in ("done", "failed"):
            break
        time.sleep(0.1)
    assert state == "done"


def test_token_required(tmp_path):
    svc = Service(tmp_path)
    with ServiceThread(svc, token="s3cret-token") as st:
        url = st.endpoints.http_url
        for method, path in (("GET", "/v1/status"), ("GET", "/"), ("POST", "/v1/jobs"), ("GET", "/v1/jobs")):
            r = httpx.request(method, url + path, timeout=10)
            assert r.status_code == 401 and "Bearer" in r.json()["error"]
        bad = httpx.get(url + "/v1/status", headers={"Authorization": "Bearer wrong"}, timeout=10)
        assert bad.status_code == 401
        ok = httpx.get(url + "/v1/status", headers={"Authorization": "Bearer s3cret-token"}, timeout=10)
        assert ok.status_code == 200
        with httpx.Client(base_url=url, timeout=10, follow_redirects=True) as browser:
            assert browser.get("/?token=s3cret-token").status_code == 200  # sets the cookie
            assert browser.get("/v1/jobs").status_code == 200


def test_opcua_whole_job(served, case_files):
    from asyncua import Client, ua

    from batloc.service.opcua import NAMESPACE

    async def drive():
        # a generous watchdog: the server answers while a job computes, but two busy cores may be slow
        async with Client(served["st"].endpoints.opcua_url, timeout=TIMEOUT, watchdog_intervall=10.0) as cl:
            idx = await cl.get_namespace_index(NAMESPACE)
            obj = await cl.nodes.objects.get_child(f"{idx}:batloc")
            summary = json.loads(await obj.call_method(f"{idx}:PrepareModule", "twin-ua", case_files["reference"],
                                                       "ply", case_files["points"], b"", "0,0,1"))
            assert summary["support_points"] == len(case_files["case"].points)
            jid = await obj.call_method(f"{idx}:StartJob", "twin-ua", json.dumps(case_files["calibration"]), "B",
                                        ua.Variant(0.0, ua.VariantType.Double))
            for a, data in case_files["views"]:
                n = await obj.call_method(f"{idx}:AddView", jid, ua.Variant(float(a), ua.VariantType.Double), data)
                assert n > 1000
            with pytest.raises(ua.uaerrors.BadInvalidState):  # the same angle again
                await obj.call_method(f"{idx}:AddView", jid, ua.Variant(0.0, ua.VariantType.Double),
                                      case_files["views"][0][1])
            assert "already has a view" in await (await obj.get_child(f"{idx}:LastError")).read_value()
            status, result = await obj.call_method(f"{idx}:Finish", jid)
            ids = await (await obj.get_child(f"{idx}:LastPointIds")).read_value()
            robot = await (await obj.get_child(f"{idx}:LastPointsRobot")).read_value()
            last = await (await obj.get_child(f"{idx}:LastJobId")).read_value()
            with pytest.raises(ua.uaerrors.BadNotFound):
                await obj.call_method(f"{idx}:StartJob", "missing", json.dumps(case_files["calibration"]), "",
                                      ua.Variant(0.0, ua.VariantType.Double))
            return jid, status, json.loads(result), ids, robot, last

    jid, status, result, ids, robot, last = asyncio.run(asyncio.wait_for(drive(), 120))
    case = case_files["case"]
    assert last == jid and status == result["status"] and status in ("ok", "partial")
    assert list(ids) == list(case.points.ids)
    err = np.linalg.norm(np.reshape(robot, (-1, 3)) - case.truth.robot, axis=1)
    assert np.median(err) < 1.0


def test_operator_page_in_headless_browser(served, finished_job, tmp_path):
    from _browser import browser_page
    from PIL import Image

    url = served["st"].endpoints.http_url
    with browser_page() as (page, errors):
        page.goto(url + "/", timeout=30_000)
        page.wait_for_selector(f"tr[data-job='{finished_job['id']}']", timeout=20_000)
        page.click(f"tr[data-job='{finished_job['id']}']")
        page.wait_for_function("window.batlocView && window.batlocView.job === "
                               f"'{finished_job['id']}' && window.batlocView.rendered > 0", timeout=20_000)
        n_points = page.evaluate("window.batlocView.points")
        rows = page.locator("#points tbody tr").count()
        shot = tmp_path / "page.png"
        page.locator("#view").screenshot(path=str(shot))
    assert not errors, errors
    assert n_points == rows == len(finished_job["response"].json()["points"])
    img = np.asarray(Image.open(shot).convert("RGB"), float)
    assert img.std() > 10, "the 3D view looks blank"
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    green = (g > 150) & (r < 120) & (b < 120)   # ok support points
    assert green.sum() > 50, f"only {green.sum()} green pixels: the support points are not drawn"


def test_streaming_hook_gets_views_merged_as_they_arrived(served, case_files, monkeypatch):
    """Where batloc.localize takes ``merged=`` (see docs/service.md), the service preprocesses each
    view on arrival and hands over the merge; it equals merging all views at the end."""
    import batloc.pipeline as pipeline
    from batloc.acquisition import merge_views

    seen = {}

    def localize(reference, points, *, merged=None, views=None, calibration=None, config=None, table_angle_deg=0.0):
        seen["merged"] = merged
        seen["views"] = views
        raise RuntimeError("stop here")

    monkeypatch.setattr(pipeline, "localize", localize)
    c = served["client"]
    jid = _job(c, case_files["calibration"])
    for a, data in case_files["views"][:3]:
        assert c.put(f"/v1/jobs/{jid}/views/{a:g}", content=data).status_code == 202
    assert served["svc"].job(jid).merger.n_views == 3
    assert c.post(f"/v1/jobs/{jid}/finish").status_code == 500
    m = seen["merged"]
    assert m is not None and seen["views"] is None and m.n_views == 3
    want = merge_views([(a, io.read_cloud(case_files["dir"] / f"view_{i:02d}.ply"))
                        for i, (a, _) in enumerate(case_files["views"][:3])],
                       np.asarray(case_files["calibration"]["object_to_camera"]))
    np.testing.assert_allclose(m.cloud.points, want.cloud.points, atol=1e-9)


def test_upload_limit_and_unexpected_error(tmp_path, monkeypatch):
    svc = Service(tmp_path, ServiceLimits(max_module_bytes=4096))
    with ServiceThread(svc) as st, httpx.Client(base_url=st.endpoints.http_url, timeout=10) as c:
        r = c.put("/v1/modules/big", files={"reference": ("r.stl", b"x" * 8192), "points": ("p.csv", b"id,x,y,z\n")})
        assert r.status_code == 413 and "allowed" in r.json()["error"]
        r = c.put("/v1/modules/nopoints", files={"reference": ("r.stl", b"x" * 100)})
        assert r.status_code == 400 and "points" in r.json()["error"]
        monkeypatch.setattr(svc, "status", lambda: 1 / 0)  # a bug behind a route
        r = c.get("/v1/status")
        assert r.status_code == 500 and r.json()["error"].startswith("internal error") and "Traceback" not in r.text
        assert c.get("/v1/modules").status_code == 200
        assert c.get("/no/such/route").json()["error"]


def test_restart_finds_module_types_again(served, case_files):
    """A service started on the same state folder prepares its module types from the saved uploads,
    its references from the disk cache (not rebuilt)."""
    state = served["svc"].modules.state_dir
    cached = {p: p.stat().st_mtime_ns for p in (state / "cache").glob("*.ply")}
    assert cached
    again = Service(state)
    try:
        assert "twin" in again.modules.load_saved()
        # a cache hit writes nothing: the same entries, untouched
        assert {p: p.stat().st_mtime_ns for p in (state / "cache").glob("*.ply")} == cached
        ref0 = served["svc"].modules.reference("twin", served["svc"].default_config)
        ref1 = again.modules.reference("twin", again.default_config)
        np.testing.assert_array_equal(ref0.points, ref1.points)
        assert again.modules.get("twin").summary()["support_points"] == len(case_files["case"].points)
    finally:
        again.close()


def test_opcua_user_and_certificate(tmp_path):
    """Exposed: only the user with the password, over a signed and encrypted channel."""
    from asyncua import Client, ua
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
    from cryptography.x509.oid import ExtendedKeyUsageOID

    from batloc.service.opcua import NAMESPACE

    async def certs():
        for who, use in (("server", ExtendedKeyUsageOID.SERVER_AUTH), ("client", ExtendedKeyUsageOID.CLIENT_AUTH)):
            await setup_self_signed_certificate(tmp_path / f"{who}.pem", tmp_path / f"{who}.der",
                                                f"urn:batloc:test:{who}", "127.0.0.1", [use], {"commonName": who})

    asyncio.run(certs())
    svc = Service(tmp_path / "state")
    with ServiceThread(svc, opcua=True, opcua_user=("batloc", "a-long-test-token"),
                       opcua_cert=(str(tmp_path / "server.der"), str(tmp_path / "server.pem"))) as st:
        url = st.endpoints.opcua_url

        async def plain():
            async with Client(url, timeout=10) as cl:  # anonymous and unencrypted: refused
                await cl.nodes.objects.get_children()

        async def secure(password):
            cl = Client(url, timeout=10, watchdog_intervall=10.0)
            cl.application_uri = "urn:batloc:test:client"
            await cl.set_security(SecurityPolicyBasic256Sha256, str(tmp_path / "client.der"),
                                  str(tmp_path / "client.pem"), server_certificate=str(tmp_path / "server.der"))
            cl.set_user("batloc")
            cl.set_password(password)
            async with cl:
                idx = await cl.get_namespace_index(NAMESPACE)
                obj = await cl.nodes.objects.get_child(f"{idx}:batloc")
                with pytest.raises(ua.uaerrors.BadNotFound):
                    await obj.call_method(f"{idx}:StartJob", "nope", "{}", "", ua.Variant(0.0, ua.VariantType.Double))
                return True

        with pytest.raises(Exception):
            asyncio.run(asyncio.wait_for(plain(), 30))
        with pytest.raises(Exception):
            asyncio.run(asyncio.wait_for(secure("wrong"), 30))
        assert asyncio.run(asyncio.wait_for(secure("a-long-test-token"), 30))
