"""Optional API keys (DESIGN section 4: 401 without a valid key when keys are configured)."""

from __future__ import annotations

import pytest
from servicekit import asgi_client, assert_problem, tiny_settings
from starlette.requests import HTTPConnection

from service.auth import api_key_ok, presented_api_key
from service.settings import Settings

pytestmark = pytest.mark.anyio
KEYS = "key-one-123456,key-two-abcdef"


def test_api_key_ok_compares_against_every_key():
    settings = tiny_settings(api_keys=KEYS)
    assert settings.api_keys == ["key-one-123456", "key-two-abcdef"]
    assert api_key_ok("key-two-abcdef", settings)
    assert not api_key_ok("key-two-abcde", settings)  # a prefix is not the key
    assert not api_key_ok("key-two-abcdef ", settings)
    assert not api_key_ok("", settings)
    assert not api_key_ok(None, settings)


def test_no_keys_means_no_auth():
    assert api_key_ok(None, tiny_settings(api_keys=""))
    assert tiny_settings(api_keys=" , ").api_keys == []


def test_keys_from_the_environment(monkeypatch):
    monkeypatch.setenv("LLMI3D_API_KEYS", KEYS)
    assert Settings().api_keys == ["key-one-123456", "key-two-abcdef"]
    monkeypatch.setenv("LLMI3D_API_KEYS", "bad key")
    with pytest.raises(ValueError, match="without spaces"):
        Settings()


def _connection(kind: str, headers: dict[str, str], query: bytes = b"") -> HTTPConnection:
    scope = {
        "type": kind,
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
        "query_string": query,
        "path": "/",
    }
    return HTTPConnection(scope)


def test_presented_key_sources():
    assert presented_api_key(_connection("http", {"Authorization": "Bearer abc"})) == "abc"
    assert presented_api_key(_connection("http", {"authorization": "bearer  abc "})) == "abc"
    assert presented_api_key(_connection("http", {"X-API-Key": "xyz"})) == "xyz"
    assert presented_api_key(_connection("http", {"Authorization": "Basic abc"})) is None
    # the query parameter counts for WebSockets only (browsers cannot set WS headers)
    assert presented_api_key(_connection("http", {}, b"api_key=q")) is None
    assert presented_api_key(_connection("websocket", {}, b"api_key=q")) == "q"


async def test_ground_needs_a_key(make_app, kitti_url):
    body = {"image": kitti_url, "prompt": {"text": "car"}}
    async with asgi_client(make_app(api_keys=KEYS)) as client:
        none = await client.post("/ground", json=body)
        wrong = await client.post("/ground", json=body, headers={"Authorization": "Bearer nope"})
        bearer = await client.post(
            "/ground", json=body, headers={"Authorization": "Bearer key-one-123456"}
        )
        header = await client.post("/ground", json=body, headers={"X-API-Key": "key-two-abcdef"})
        health = await client.get("/health/ready")
        metrics = await client.get("/metrics")
        metrics_keyed = await client.get("/metrics", headers={"X-API-Key": "key-two-abcdef"})
    for r in (none, wrong, metrics):
        assert_problem(r, 401)
        assert r.headers["www-authenticate"].startswith("Bearer")
    assert bearer.status_code == header.status_code == 200
    assert health.status_code == 200  # probes need no key
    assert metrics_keyed.status_code == 200  # /metrics does, by default, when keys are on


async def test_metrics_can_be_opened_to_scrapers(make_app):
    async with asgi_client(make_app(api_keys=KEYS, metrics_require_key=False)) as client:
        open_metrics = await client.get("/metrics")
    async with asgi_client(make_app()) as client:
        no_keys = await client.get("/metrics")
    assert open_metrics.status_code == no_keys.status_code == 200
    assert b"llmi3d_queue_depth" in open_metrics.content


async def test_auth_is_checked_before_the_body(make_app):
    """Without a key even a broken body is a 401: nothing is parsed for strangers."""
    async with asgi_client(make_app(api_keys=KEYS)) as client:
        r = await client.post(
            "/ground", content=b"\xff" * 100, headers={"content-type": "application/json"}
        )
    assert_problem(r, 401)


def test_auth_over_a_real_server(tiny_grounder, kitti_url):
    from servicekit import serve

    body = {"image": kitti_url, "prompt": {"text": "car"}}
    with serve(tiny_settings(api_keys=KEYS), grounder=tiny_grounder) as live, live.client() as c:
        assert_problem(c.post("/ground", json=body), 401)
        assert (
            c.post("/ground", json=body, headers={"X-API-Key": "key-one-123456"}).status_code == 200
        )
