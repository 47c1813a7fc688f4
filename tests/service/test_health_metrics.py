"""Liveness, readiness and Prometheus metrics (DESIGN section 4), in-process via ASGITransport."""

from __future__ import annotations

import threading

import anyio
import httpx
import pytest
from servicekit import KITTI_K, asgi_client, assert_problem, metric_samples, tiny_settings

from service.main import create_app

pytestmark = pytest.mark.anyio


async def test_live_and_ready_once_loaded(make_app):
    async with asgi_client(make_app()) as client:
        live = await client.get("/health/live")
        ready = await client.get("/health/ready")
    assert live.status_code == 200 and live.json() == {"status": "alive"}
    assert ready.status_code == 200 and ready.json() == {"status": "ready", "model": "llmi3d-tiny"}


async def test_not_ready_while_loading(monkeypatch, tiny_grounder, kitti_url):
    import model.pipeline.grounder

    gate = threading.Event()

    def slow_load(name, device="cpu", dtype=None, detector_threads=1):
        gate.wait(30)
        return tiny_grounder

    monkeypatch.setattr(
        model.pipeline.grounder.Grounder, "from_pretrained", staticmethod(slow_load)
    )
    app = create_app(tiny_settings())
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://asgi") as client:
            assert (await client.get("/health/live")).status_code == 200
            ready = assert_problem(await client.get("/health/ready"), 503)
            assert "loading" in ready["detail"]
            busy = await client.post("/ground", json={"image": kitti_url, "prompt": {"text": "c"}})
            assert_problem(busy, 503)
            assert busy.headers["retry-after"]
            gate.set()
            with anyio.fail_after(30):
                while (await client.get("/health/ready")).status_code != 200:
                    await anyio.sleep(0.02)
            ok = await client.post("/ground", json={"image": kitti_url, "prompt": {"text": "c"}})
            assert ok.status_code == 200


async def test_failed_load_is_unready_and_not_live():
    app = create_app(tiny_settings(model="no-such-model"))
    async with asgi_client(app) as client:
        ready = assert_problem(await client.get("/health/ready"), 503)
        live = assert_problem(await client.get("/health/live"), 503)
    assert "failed" in ready["detail"] and "failed" in live["detail"]


async def test_metrics_after_a_request(make_app, kitti_url):
    app = make_app()
    async with asgi_client(app) as client:
        ok = await client.post(
            "/ground", json={"image": kitti_url, "camera": KITTI_K, "prompt": {"text": "car"}}
        )
        bad = await client.post("/ground", json={"image": kitti_url, "prompt": {"text": ""}})
        r = await client.get("/metrics")
    assert ok.status_code == 200 and bad.status_code == 422
    assert r.headers["content-type"].startswith("text/plain")
    text = r.text
    responses = metric_samples(text, "llmi3d_responses_total")
    assert responses['{route="/ground",status="200"}'] == 1
    assert responses['{route="/ground",status="422"}'] == 1
    assert metric_samples(text, "llmi3d_batch_size_count")[""] == 1
    assert metric_samples(text, "llmi3d_queue_wait_seconds_count")[""] == 1
    stages = metric_samples(text, "llmi3d_stage_seconds_count")
    for stage in ("decode", "preprocess", "model", "postprocess", "total"):
        assert stages[f'{{stage="{stage}"}}'] == 1, stage
    assert metric_samples(text, "llmi3d_queue_depth")[""] == 0
    assert metric_samples(text, "llmi3d_inflight_requests")[""] == 0
    assert metric_samples(text, "llmi3d_ready")[""] == 1


async def test_each_app_has_its_own_registry(make_app, kitti_url):
    first, second = make_app(), make_app()
    async with asgi_client(first) as client:
        await client.post("/ground", json={"image": kitti_url, "prompt": {"text": "car"}})
    async with asgi_client(second) as client:
        text = (await client.get("/metrics")).text
    assert '{route="/ground",status="200"}' not in "".join(
        metric_samples(text, "llmi3d_responses_total")
    )


async def test_unmatched_paths_share_one_label(make_app):
    async with asgi_client(make_app()) as client:
        for path in ("/a", "/b/c", "/d?e=f"):
            assert_problem(await client.get(path), 404)
        text = (await client.get("/metrics")).text
    assert metric_samples(text, "llmi3d_responses_total")['{route="unmatched",status="404"}'] == 3


async def test_unexpected_error_is_a_bare_500_with_request_id(make_app, kitti_url, caplog):
    class Broken:
        name, config = "broken", None

    app = make_app()

    async with asgi_client(app) as client:
        app.state.grounding.grounder = Broken()  # no prepare(): an AttributeError in the route
        r = await client.post(
            "/ground",
            json={"image": kitti_url, "prompt": {"text": "car"}},
            headers={"X-Request-ID": "trace-me"},
        )
    problem = assert_problem(r, 500)
    assert problem["detail"] == "internal error" and "Attribute" not in r.text
    assert any("trace-me" in record.getMessage() for record in caplog.records)
