"""Regression tests for the outside audit (issue 17): each failed before its fix.

Slow clients, header limits and hang-ups are real sockets against real uvicorn (``serve``, run
as ``llmi3d serve`` runs it); the rest go through the ASGI app or a real WebSocket.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
import websockets
from servicekit import (
    asgi_client,
    assert_problem,
    crafted_png,
    data_url,
    serve,
    tiny_settings,
    until,
)

from service.errors import ProblemError
from service.fetch import FETCH_FAILED, fetch_image, public_address

pytestmark = pytest.mark.anyio

# ---- raw sockets ---------------------------------------------------------------------------


def _connect(url: str) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=30)
    return sock


def _read_response(sock: socket.socket) -> tuple[int, dict[str, str], bytes]:
    """Status, headers and body of the one response on ``sock`` (until the server closes)."""
    data = b""
    with contextlib.suppress(OSError):
        while chunk := sock.recv(65536):
            data += chunk
            if b"\r\n\r\n" in data:
                head, _, body = data.partition(b"\r\n\r\n")
                headers = dict(
                    line.decode().lower().split(": ", 1) for line in head.split(b"\r\n")[1:]
                )
                if len(body) >= int(headers.get("content-length", 1 << 30)):
                    break
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = dict(line.lower().split(": ", 1) for line in lines[1:] if ": " in line)
    return int(lines[0].split()[1]), headers, body


def _png(width: int, height: int) -> bytes:
    image = np.full((height, width, 3), 128, np.uint8)  # (H, W, 3)
    return cv2.imencode(".png", image)[1].tobytes()


@pytest.fixture(scope="module")
def small_png() -> bytes:
    return _png(64, 48)


# ---- 1. slow uploads ------------------------------------------------------------------------


def test_trickling_uploads_hold_no_queue_slot(tiny_grounder, small_png):
    """Clients that never finish their body neither fill the queue nor stay forever."""
    settings = tiny_settings(max_queue=2, body_timeout_s=2.0)
    body = json.dumps({"image": data_url(small_png), "prompt": {"text": "car"}}).encode()
    with serve(settings, grounder=tiny_grounder) as live:
        trickling = []
        for _ in range(8):  # four times the queue
            sock = _connect(live.url)
            sock.sendall(
                b"POST /ground HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                + f"Content-Length: {len(body)}\r\n\r\n".encode()
                + body[:10]
            )
            trickling.append(sock)
        end = time.monotonic() + 30
        while live.metric("llmi3d_inflight_requests") < 8 and time.monotonic() < end:
            time.sleep(0.01)  # every trickler is inside the route, reading its body

        with live.client() as client:
            headers = {"content-type": "application/json"}
            statuses = [
                client.post("/ground", content=body, headers=headers).status_code for _ in range(6)
            ]
        assert statuses == [200] * 6  # before: 503 "queue full" while the uploads trickled

        for sock in trickling:  # then the body deadline cuts each of them off
            status, headers, payload = _read_response(sock)
            assert status == 408
            assert headers["content-type"].startswith("application/problem+json")
            assert "did not arrive" in json.loads(payload)["detail"]
            sock.close()


# ---- 6. limits below the app -----------------------------------------------------------------


@pytest.fixture(scope="module")
def limited(tiny_grounder) -> Iterator[Any]:
    settings = tiny_settings(
        max_header_bytes=4096, max_header_count=20, header_timeout_s=0.5, max_connections=6
    )
    with serve(settings, grounder=tiny_grounder) as live:
        yield live


def test_oversized_head_is_431_problem_json(limited):
    for head in (
        b"GET /health/live HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 8000 + b"\r\n\r\n",
        b"GET /health/live HTTP/1.1\r\nHost: x\r\n"
        + b"".join(b"X-%d: 1\r\n" % i for i in range(50))
        + b"\r\n",
        b"GET /health/live?" + b"q" * 8000 + b" HTTP/1.1\r\nHost: x\r\n\r\n",
    ):
        with _connect(limited.url) as sock:
            sock.sendall(head)
            status, headers, body = _read_response(sock)
        assert status == 431
        assert headers["content-type"] == "application/problem+json"
        assert json.loads(body)["status"] == 431


def test_a_head_that_never_ends_is_cut_off(limited):
    with _connect(limited.url) as sock:
        sock.sendall(b"GET /health/live HTTP/1.1\r\nHost: x\r\n")  # never the blank line
        status, _, body = _read_response(sock)
    assert status == 408 and json.loads(body)["title"] == "Request Timeout"
    with _connect(limited.url) as sock:  # a connection that sends nothing at all
        status, _, _ = _read_response(sock)
    assert status == 408


def test_uvicorn_parse_errors_are_problem_json(limited):
    with _connect(limited.url) as sock:
        sock.sendall(b"NOT HTTP AT ALL\r\n\r\n")
        status, headers, body = _read_response(sock)
    assert status == 400
    assert headers["content-type"] == "application/problem+json"
    assert json.loads(body)["detail"] == "the request is not valid HTTP/1.1"


def test_normal_requests_pass_the_limits(limited):
    with limited.client() as client:
        r = client.get("/health/ready", headers={f"X-{i}": "v" * 100 for i in range(10)})
    assert r.status_code == 200


def test_connections_over_the_cap_get_503(limited):
    idle = [_connect(limited.url) for _ in range(6)]
    try:
        connections = limited.server.server_state.connections
        until(lambda: len(connections) >= 6, "the server holds the idle connections")
        with _connect(limited.url) as sock:
            sock.sendall(b"GET /health/live HTTP/1.1\r\nHost: x\r\n\r\n")
            status, headers, body = _read_response(sock)
        assert status == 503
        assert headers["content-type"] == "application/problem+json"
        assert headers["retry-after"] == "1" and "connection limit" in json.loads(body)["detail"]
    finally:
        for sock in idle:
            sock.close()


# ---- 9. a client hanging up mid-upload ----------------------------------------------------------


def test_hang_up_mid_upload_is_not_a_500(tiny_grounder, caplog):
    with serve(tiny_settings(), grounder=tiny_grounder) as live:
        with caplog.at_level(logging.INFO), _connect(live.url) as sock:
            sock.sendall(
                b"POST /ground HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Content-Length: 100000\r\n\r\n" + b'{"image": "data:'
            )
            end = time.monotonic() + 30
            while live.metric("llmi3d_inflight_requests") < 1 and time.monotonic() < end:
                time.sleep(0.01)
        end = time.monotonic() + 30
        while (
            live.metric("llmi3d_responses_total", route="/ground", status="499") < 1
            and time.monotonic() < end
        ):
            time.sleep(0.01)
        assert live.metric("llmi3d_responses_total", route="/ground", status="499") == 1
        assert live.metric("llmi3d_responses_total", route="/ground", status="500") == 0
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert errors == [], [r.getMessage() for r in errors]


# ---- 4. secrets in logs -------------------------------------------------------------------------


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


def test_api_keys_never_reach_the_logs(tiny_grounder, small_png):
    key = "key-secret-123456"
    lines = _Lines()
    loggers = [logging.getLogger(name) for name in ("uvicorn.access", "uvicorn.error")]
    with serve(tiny_settings(api_keys=[key]), grounder=tiny_grounder, log_level="info") as live:
        for logger in loggers:
            logger.addHandler(lines)
        try:
            with live.client() as client:
                client.get(f"/health/ready?api_key={key}")
                client.get("/health/ready?api_key=wrong-secret-987&x=1")
            ws = live.url.replace("http", "ws")

            async def chat() -> None:
                for presented in (key, "wrong-secret-987"):
                    async with websockets.connect(f"{ws}/chat?api_key={presented}") as socket_:
                        with contextlib.suppress(websockets.ConnectionClosed):
                            await socket_.recv()

            asyncio.run(chat())
        finally:
            for logger in loggers:
                logger.removeHandler(lines)
    text = "\n".join(lines.lines)
    assert "GET /health/ready?api_key=[redacted]" in text  # the line is there, the key is not
    assert "/chat?api_key=[redacted]" in text
    assert key not in text and "wrong-secret" not in text


# ---- 5. SSRF ---------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "address",
    [
        "127.0.0.1",
        "10.1.2.3",
        "172.16.0.1",
        "192.168.1.1",
        "169.254.169.254",
        "100.64.0.1",
        "0.0.0.0",
        "224.0.0.1",
        "240.0.0.1",
        "255.255.255.255",
        "::1",
        "::",
        "fe80::1",
        "fc00::1",
        "ff02::1",
        "::ffff:127.0.0.1",
        "::ffff:10.0.0.1",
        "2002:7f00:1::",  # 6to4 of 127.0.0.1
        "64:ff9b::a9fe:a9fe",  # NAT64 of 169.254.169.254
    ],
)
def test_non_public_addresses_are_refused(address):
    import ipaddress

    assert not public_address(ipaddress.ip_address(address))


def test_public_addresses_are_allowed():
    import ipaddress

    for address in ("93.184.216.34", "2606:2800:220:1:248:1893:25c8:1946", "::ffff:8.8.8.8"):
        assert public_address(ipaddress.ip_address(address))


async def test_image_urls_to_local_services_are_refused_alike(make_app):
    app = make_app(allow_image_urls=True, image_url_timeout_s=5)
    urls = [
        "http://127.0.0.1:8000/metrics",
        "http://localhost/",
        "http://127.1/",
        "http://2130706433/",
        "http://0x7f000001/",
        "http://[::1]:22/",
        "http://[::ffff:127.0.0.1]/",
        "http://169.254.169.254/latest/meta-data/",
        "http://10.0.0.1/",
        "https://user:pw@127.0.0.1/",
        "http://no-such-host.invalid/",
    ]
    async with asgi_client(app) as client:
        for url in urls:
            r = await client.post("/ground", json={"image": url, "prompt": {"text": "car"}})
            assert assert_problem(r, 400)["detail"] == FETCH_FAILED, url


async def test_one_deadline_covers_the_whole_fetch():
    """A server that sends a byte every 0.2 s forever is cut off by the total deadline (the old
    per-read timeout never fired)."""

    async def trickle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        await reader.readuntil(b"\r\n\r\n")
        writer.write(b"HTTP/1.1 200 OK\r\nContent-Length: 1000000\r\n\r\n")
        with contextlib.suppress(ConnectionError):
            while True:
                writer.write(b"x")
                await writer.drain()
                await asyncio.sleep(0.2)

    server = await asyncio.start_server(trickle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server, asyncio.timeout(60):  # a guard: the fetch itself must end far sooner
        with pytest.raises(ProblemError) as info:
            await fetch_image(
                f"http://127.0.0.1:{port}/img.png",
                max_bytes=10**7,
                timeout_s=1.0,
                allowed=lambda _: True,
            )
    assert info.value.status == 400 and info.value.detail == FETCH_FAILED


# ---- 3, 10: input checks ------------------------------------------------------------------------


async def test_tiny_fov_is_422_not_500(make_app, small_png):
    async with asgi_client(make_app()) as client:
        for fov in (1e-322, 5e-324, 1e-300):
            body = {"image": data_url(small_png), "prompt": {"text": "car"}}
            body["camera"] = {"fov_deg": fov}
            r = await client.post("/ground", json=body)
            problem = assert_problem(r, 422)
            assert problem["errors"][0]["loc"] == ["body", "camera", "fov_deg"]


@pytest.mark.parametrize(
    "prompt",
    [
        {"text": "car", "point_2d": [0, False]},
        {"text": "car", "point_2d": [True, 1]},
        {"text": "car", "box_2d": [0, 0, "10", 10]},
    ],
)
async def test_booleans_and_strings_are_not_coordinates(make_app, small_png, prompt):
    async with asgi_client(make_app()) as client:
        r = await client.post("/ground", json={"image": data_url(small_png), "prompt": prompt})
    assert_problem(r, 422)


async def test_charset_latin_1_is_honoured(make_app, small_png):
    body = json.dumps(
        {"image": data_url(small_png), "prompt": {"text": "café"}}, ensure_ascii=False
    ).encode("latin-1")
    async with asgi_client(make_app()) as client:
        ok = await client.post(
            "/ground", content=body, headers={"content-type": "application/json; charset=latin-1"}
        )
        unknown = await client.post(
            "/ground", content=body, headers={"content-type": "application/json; charset=x-nope"}
        )
    assert ok.status_code == 200, ok.text
    assert ok.json()["detections"][0]["label"] == "café"  # read as UTF-8 it was a 400
    assert_problem(unknown, 415)


async def test_default_camera_serves_a_thin_strip(make_app):
    async with asgi_client(make_app()) as client:
        r = await client.post(
            "/ground", json={"image": data_url(_png(1, 16000)), "prompt": {"text": "pole"}}
        )
    if r.status_code != 200:  # the model may refuse the strip, but never blame the camera
        problem = assert_problem(r, r.status_code)
        assert "camera" not in json.dumps(problem.get("errors", [])), problem
        assert r.status_code < 500
    else:
        assert r.json()["camera"]["source"] == "default_fov"


# ---- 7. pixels ------------------------------------------------------------------------------


async def test_decoded_pixel_cap_is_below_36_mp(make_app):
    async with asgi_client(make_app()) as client:
        bomb = crafted_png(6000, 6000, rows=1)  # a 105 KB PNG of 6000 x 6000 decoded
        r = await client.post("/ground", json={"image": data_url(bomb), "prompt": {"text": "x"}})
    assert "pixels" in assert_problem(r, 413)["detail"]


def test_pixel_budget_covers_requests_and_chat_images(tiny_grounder):
    """A chat session's image holds its pixels; over the budget is 503 + Retry-After."""
    image = data_url(_png(100, 100))
    settings = tiny_settings(max_image_pixels=10_000, max_pixels_in_flight=15_000)
    body = {"image": image, "prompt": {"text": "car"}}
    with serve(settings, grounder=tiny_grounder) as live, live.client() as client:
        assert client.post("/ground", json=body).status_code == 200

        async def hold_then_ground() -> tuple[httpx.Response, float]:
            ws = live.url.replace("http", "ws") + "/chat"
            async with websockets.connect(ws, max_size=None) as chat:
                await chat.recv()  # session.created
                await chat.send(json.dumps({"type": "session.update", "image": image}))
                assert json.loads(await chat.recv())["type"] == "session.updated"
                camera_only = {"type": "session.update", "camera": {"fov_deg": 70}}
                await chat.send(json.dumps(camera_only))  # same pixels: the same lease
                assert json.loads(await chat.recv())["type"] == "session.updated"
                held = live.metric("llmi3d_decoded_pixels")
                refused = await asyncio.to_thread(client.post, "/ground", json=body)
            return refused, held

        refused, held = asyncio.run(hold_then_ground())
        assert held == 10_000
        assert_problem(refused, 503)
        assert refused.headers["retry-after"] == "1"
        end = time.monotonic() + 10
        while live.metric("llmi3d_decoded_pixels") > 0 and time.monotonic() < end:
            time.sleep(0.01)  # the session's cleanup runs after the socket closes
        assert client.post("/ground", json=body).status_code == 200  # the lease came back
        assert live.metric("llmi3d_decoded_pixels") == 0


# ---- 2. chat request ids are per session ------------------------------------------------------


class GatedGrounder:
    """The tiny grounder whose decoding steps wait for ``gate``: generations overlap for sure."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.gate = threading.Event()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def step(self, live: list[Any]) -> Any:
        self.gate.wait(30)
        return self.inner.step(live)


def test_every_session_may_number_its_requests_from_1(tiny_grounder):
    grounder = GatedGrounder(tiny_grounder)
    with serve(tiny_settings(chat_max_new_tokens=4), grounder=grounder) as live:
        ws = live.url.replace("http", "ws") + "/chat"
        image = data_url(_png(64, 48))

        async def session() -> Any:
            chat = await websockets.connect(ws, max_size=None)
            await chat.recv()
            await chat.send(json.dumps({"type": "session.update", "image": image}))
            await chat.recv()
            return chat

        async def until_done(chat: Any) -> list[dict[str, Any]]:
            frames = []
            while True:
                frame = json.loads(await chat.recv())
                frames.append(frame)
                if frame["type"] in ("response.done", "error"):
                    return frames

        async def run() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
            a, b, c = await session(), await session(), await session()
            engine = live.app.state.grounding.engine
            ask = {"type": "chat.message", "request_id": "1", "text": "what is it?"}
            for chat in (a, b, c):
                await chat.send(json.dumps(ask))
            end = time.monotonic() + 30
            while engine.active < 3 and time.monotonic() < end:
                await asyncio.sleep(0.01)
            assert engine.active == 3  # three generations all called "1" at once
            await c.close()  # c's cleanup cancels its "1", not a's or b's
            while engine.active > 2 and time.monotonic() < end:
                await asyncio.sleep(0.01)
            grounder.gate.set()
            frames = await asyncio.gather(until_done(a), until_done(b))
            await a.close()
            await b.close()
            return frames

        frames_a, frames_b = asyncio.run(run())
    for frames in (frames_a, frames_b):
        assert frames[-1]["type"] == "response.done", frames[-1]
        assert frames[-1]["status"] == "completed" and frames[-1]["request_id"] == "1"


# ---- 3 on /chat ---------------------------------------------------------------------------------


def test_tiny_fov_in_session_update_is_an_error_frame(live_server):
    ws = live_server.url.replace("http", "ws") + "/chat"

    async def run() -> tuple[dict[str, Any], dict[str, Any]]:
        async with websockets.connect(ws, max_size=None) as chat:
            await chat.recv()
            update = {
                "type": "session.update",
                "request_id": "u1",
                "image": data_url(_png(64, 48)),
                "camera": {"fov_deg": 1e-322},
            }
            await chat.send(json.dumps(update))
            error = json.loads(await chat.recv())
            await chat.send(json.dumps({"type": "ping", "request_id": "p"}))
            return error, json.loads(await chat.recv())

    error, pong = asyncio.run(run())
    assert error["type"] == "error" and error["error"]["status"] == 422
    assert pong["type"] == "pong"  # the session stayed open (before: closed with 1011)
