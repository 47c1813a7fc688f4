"""The Python SDK (clients/sdk.py): retries, timeouts and error mapping on httpx.MockTransport,
then the real thing against a uvicorn server on loopback with the `tiny` model."""

from __future__ import annotations

import asyncio
import email.utils
import json
import socket
import threading
import time

import httpx
import numpy as np
import pytest
from client_helpers import make_detection, response_body

from clients import (
    AsyncGroundingClient,
    BadRequest,
    ChatSession,
    ConnectionFailed,
    DetectionEvent,
    Done,
    GroundingClient,
    GroundingResult,
    Overloaded,
    PayloadTooLarge,
    ProblemError,
    RequestTimeout,
    ServerError,
    TextDelta,
    Timeout,
    Unauthorized,
    UnsupportedMediaType,
    ValidationFailed,
)
from clients.chat import chat_url
from clients.errors import parse_retry_after
from clients.images import encode_image, to_rgb_array
from clients.results import project_points
from service.protocol import GroundResponse
from tests.service.servicekit import free_port

IMAGE = np.full((48, 64, 3), 127, dtype=np.uint8)  # (H, W, 3)
OK_BODY = response_body([make_detection((1.0, 0.5, 12.0), (4.0, 1.5, 1.8), 0.2)])


def problem(status: int, title: str = "Error", **extra) -> dict:
    return {"type": "about:blank", "title": title, "status": status, "detail": "d",
            "request_id": "rid-1", **extra}  # fmt: skip


class Server:
    """A MockTransport script: answers in turn, counting attempts and keeping the requests."""

    def __init__(self, *answers) -> None:
        self.answers = list(answers)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        answer = self.answers.pop(0) if len(self.answers) > 1 else self.answers[0]
        if isinstance(answer, Exception):
            raise answer
        return answer


def ok() -> httpx.Response:
    return httpx.Response(200, json=OK_BODY, headers={"X-Request-ID": "rid-ok"})


def err(status: int, headers: dict | None = None, **extra) -> httpx.Response:
    return httpx.Response(
        status,
        content=json.dumps(problem(status, **extra)),
        headers={"Content-Type": "application/problem+json", **(headers or {})},
    )


def client_for(server: Server, **kwargs) -> tuple[GroundingClient, list[float]]:
    waits: list[float] = []
    kwargs.setdefault("jitter", lambda: 1.0)
    client = GroundingClient(
        "http://llmi3d.test", transport=httpx.MockTransport(server), sleep=waits.append, **kwargs
    )
    return client, waits


def ground(client: GroundingClient) -> GroundingResult:
    return client.ground(IMAGE, color_order="rgb", text="the car")


# --------------------------------------------------------------------------- retries


def test_retry_after_seconds_then_success():
    server = Server(err(429, {"Retry-After": "2"}), ok())
    client, waits = client_for(server)
    result = ground(client)
    assert len(server.requests) == 2
    assert waits == [2.0]
    assert result.detections[0].label == "car"
    assert result.request_id == "rid-ok"
    # one request id across the retries, so the server's logs tie them together
    ids = {r.headers["x-request-id"] for r in server.requests}
    assert len(ids) == 1


def test_retry_after_http_date():
    when = email.utils.formatdate(time.time() + 3, usegmt=True)
    server = Server(err(503, {"Retry-After": when}), ok())
    client, waits = client_for(server)
    ground(client)
    assert len(waits) == 1 and 1.5 <= waits[0] <= 3.5, waits


def test_backoff_grows_exponentially_with_jitter():
    server = Server(err(503), err(503), err(503), ok())
    client, waits = client_for(server, backoff=0.5, max_retries=3, jitter=lambda: 1.0)
    ground(client)
    assert waits == [0.5, 1.0, 2.0]
    server = Server(err(503), err(503), ok())
    client, waits = client_for(server, backoff=0.5, jitter=lambda: 0.0)
    ground(client)
    assert waits == [0.25, 0.5]  # jitter draws from [delay/2, delay]


def test_gives_up_after_max_retries_with_the_problem():
    server = Server(err(429, {"Retry-After": "1"}, title="Too Many Requests"))
    client, waits = client_for(server, max_retries=2)
    with pytest.raises(Overloaded) as info:
        ground(client)
    assert len(server.requests) == 3 and waits == [1.0, 1.0]
    assert info.value.status == 429 and info.value.retry_after == 1.0
    assert info.value.request_id == "rid-1" and info.value.title == "Too Many Requests"


def test_retry_after_beyond_the_cap_is_not_slept_through():
    server = Server(err(503, {"Retry-After": "3600"}), ok())
    client, waits = client_for(server, max_retry_wait=60)
    with pytest.raises(Overloaded) as info:
        ground(client)
    assert waits == [] and len(server.requests) == 1
    assert info.value.retry_after == 3600


def test_no_retry_on_422():
    errors = [{"loc": ["body", "camera", "fx"], "msg": "must be > 0", "type": "value_error"}]
    server = Server(err(422, errors=errors), ok())
    client, waits = client_for(server)
    with pytest.raises(ValidationFailed) as info:
        ground(client)
    assert len(server.requests) == 1 and waits == []
    assert info.value.errors[0].loc == ["body", "camera", "fx"]


@pytest.mark.parametrize(
    ("status", "cls"),
    [
        (400, BadRequest),
        (401, Unauthorized),
        (413, PayloadTooLarge),
        (415, UnsupportedMediaType),
        (422, ValidationFailed),
        (504, Timeout),
        (500, ServerError),
        (404, ProblemError),
    ],
)
def test_error_mapping_by_status(status, cls):
    server = Server(err(status))
    client, waits = client_for(server)
    with pytest.raises(cls) as info:
        ground(client)
    assert type(info.value) is cls
    assert info.value.status == status and info.value.problem.detail == "d"
    assert len(server.requests) == 1 and waits == []


def test_non_problem_error_body_still_maps():
    server = Server(httpx.Response(502, text="<html>bad gateway</html>"))
    client, _ = client_for(server)
    with pytest.raises(ServerError) as info:
        ground(client)
    assert info.value.status == 502 and "bad gateway" in info.value.detail


def test_connection_errors_are_retried_then_reported():
    refused = httpx.ConnectError("connection refused")
    server = Server(refused, refused, ok())
    client, waits = client_for(server, backoff=0.1)
    assert ground(client).detections
    assert len(server.requests) == 3 and waits == [0.1, 0.2]
    server = Server(refused)
    client, waits = client_for(server, max_retries=2, backoff=0.1)
    with pytest.raises(ConnectionFailed):
        ground(client)
    assert len(server.requests) == 3


def test_read_timeout_is_not_retried():
    server = Server(httpx.ReadTimeout("slow"), ok())
    client, waits = client_for(server)
    with pytest.raises(RequestTimeout):
        ground(client)
    assert len(server.requests) == 1 and waits == []


def test_real_timeout_against_a_silent_server():
    """A socket that accepts and never answers: the client gives up after its timeout."""
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen()
    held: list[socket.socket] = []
    stop = threading.Event()

    def accept() -> None:
        listener.settimeout(0.1)
        while not stop.is_set():
            try:
                held.append(listener.accept()[0])
            except TimeoutError:
                continue

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        url = f"http://127.0.0.1:{listener.getsockname()[1]}"
        with GroundingClient(url, timeout=0.3, max_retries=0) as client:
            started = time.monotonic()
            with pytest.raises(RequestTimeout):
                ground(client)
            assert 0.25 <= time.monotonic() - started < 3.0
    finally:
        stop.set()
        thread.join()
        for conn in held:
            conn.close()
        listener.close()


def test_parse_retry_after():
    assert parse_retry_after("7") == 7.0
    assert parse_retry_after("0.5") == 0.5
    assert parse_retry_after("-3") == 0.0
    assert parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT", now=1445412470.0) == 10.0
    assert parse_retry_after("soon") is None
    assert parse_retry_after(None) is None


# --------------------------------------------------------------------------- request shape


def test_multipart_request_shape_and_api_key():
    server = Server(ok())
    client, _ = client_for(server, api_key="sekret")
    client.ground(IMAGE, {"fov_deg": 50}, color_order="bgr", text="the car", box=(1, 2, 30, 40))
    request = server.requests[0]
    assert request.headers["authorization"] == "Bearer sekret"
    assert request.headers["content-type"].startswith("multipart/form-data")
    body = request.read()
    assert b'name="image"; filename="image.png"' in body and b"\x89PNG" in body
    start = body.index(b'name="request"')
    part = body[start:].split(b"\r\n\r\n", 1)[1].split(b"\r\n--", 1)[0]
    sent = json.loads(part)
    assert sent["prompt"] == {"text": "the car", "box_2d": [1.0, 2.0, 30.0, 40.0]}
    assert sent["camera"] == {"fov_deg": 50} and sent["task"] == "ground"
    assert sent["include"] == ["corners_2d", "corners_3d"]


def test_json_request_carries_a_data_url_and_K():
    server = Server(ok())
    client, _ = client_for(server)
    K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    client.ground(IMAGE, K, color_order="rgb", text="x", point=(3, 4), encoding="json")
    sent = json.loads(server.requests[0].read())
    assert sent["image"].startswith("data:image/png;base64,")
    assert sent["camera"] == {"K": K.tolist()} and sent["prompt"]["point_2d"] == [3.0, 4.0]
    assert "authorization" not in server.requests[0].headers


def test_bad_inputs_fail_before_any_request():
    server = Server(ok())
    client, _ = client_for(server)
    with pytest.raises(ValueError, match="color_order"):
        client.ground(IMAGE, text="the car")  # BGR or RGB? must be stated
    with pytest.raises(ValueError, match="box"):
        client.ground(IMAGE, color_order="rgb", text="x", box=(1, 2, 3))
    with pytest.raises(ValueError, match="encoding"):
        client.ground(IMAGE, color_order="rgb", text="x", encoding="xml")
    with pytest.raises(ValueError, match="camera"):
        client.ground(IMAGE, np.eye(2), color_order="rgb", text="x")
    with pytest.raises(ValueError, match="image"):
        client.ground(12345, text="x")
    assert server.requests == []
    with pytest.raises(ValueError, match="http"):
        GroundingClient("llmi3d.test:8000")
    with pytest.raises(ValueError, match="max_retries"):
        GroundingClient("http://x", max_retries=-1)


def test_image_inputs_normalise_to_the_same_pixels(tmp_path):
    from PIL import Image

    rgb = np.random.default_rng(0).integers(0, 255, (20, 30, 3), dtype=np.uint8)
    png = encode_image(rgb, "rgb")
    path = tmp_path / "x.png"
    path.write_bytes(png.data)
    sources = [
        (png.data, None),
        (path, None),
        (str(path), None),
        (rgb[..., ::-1].copy(), "bgr"),
        (Image.fromarray(rgb), None),
    ]
    for source, order in sources:
        encoded = encode_image(source, order)
        assert (encoded.width, encoded.height) == (30, 20)
        assert np.array_equal(to_rgb_array(encoded.data), rgb)
    with pytest.raises(ValueError, match="not a PNG"):
        encode_image(b"GIF89a....")
    with pytest.raises(ValueError, match="not found"):
        encode_image(tmp_path / "missing.png")
    with pytest.raises(ValueError, match="uint8"):
        encode_image(rgb.astype(np.float32), "rgb")


def test_result_helpers():
    result = GroundingResult(GroundResponse.model_validate(OK_BODY))
    (corners,) = result.corners_2d
    assert corners.shape == (8, 2) and np.isfinite(corners).all()
    omni = result.to_omni3d()
    annotation = omni["annotations"][0]
    assert annotation["dimensions"] == [1.8, 1.5, 4.0]  # [W, H, L]
    assert annotation["center_cam"] == [1.0, 0.5, 12.0]
    x1, y1, x2, y2 = annotation["bbox2D_proj"]
    assert x1 < 700 * 1.0 / 12.0 + 320 < x2 and y1 < y2
    assert omni["images"][0]["K"][0][0] == 700.0


# --------------------------------------------------------------------------- async


def test_async_client_retries_and_maps_errors():
    waits: list[float] = []

    async def sleep(seconds: float) -> None:
        waits.append(seconds)

    async def run() -> tuple[GroundingResult, int]:
        server = Server(err(503, {"Retry-After": "1.5"}), ok())
        async with AsyncGroundingClient(
            "http://llmi3d.test", transport=httpx.MockTransport(server), sleep=sleep
        ) as client:
            result = await client.ground(IMAGE, color_order="rgb", text="the car")
        bad = Server(err(415))
        async with AsyncGroundingClient(
            "http://llmi3d.test", transport=httpx.MockTransport(bad), sleep=sleep
        ) as client:
            with pytest.raises(UnsupportedMediaType):
                await client.ground(IMAGE, color_order="rgb", text="the car")
        return result, len(server.requests)

    result, attempts = asyncio.run(run())
    assert attempts == 2 and waits == [1.5]
    assert result.detections[0].depth == 12.0


# --------------------------------------------------------------------------- live server


def test_live_ground_multipart_and_json(live_server, kitti_frame):
    K = kitti_frame.K.numpy()
    with GroundingClient(live_server.url, api_key=live_server.api_key) as client:
        assert client.ready() is True
        assert client.health()
        for encoding in ("multipart", "json"):
            result = client.ground(kitti_frame.image_path, K, text="the car", encoding=encoding)
            assert result.image_size == (kitti_frame.width, kitti_frame.height)
            assert result.response.camera.source == "provided"
            np.testing.assert_allclose(result.K, K)
            assert len(result.detections) >= 1
            detection = result.detections[0]
            assert detection.corners_2d is not None and detection.corners_3d is not None
            # the server's 2D corners are its 3D corners through the K it reports
            corners = result.corners_3d[0]  # (8, 3)
            if all(detection.corners_in_front):
                np.testing.assert_allclose(
                    project_points(corners, K), result.corners_2d[0], rtol=1e-6, atol=1e-4
                )
            overlay = result.draw(kitti_frame.image_path)
            assert overlay.shape == kitti_frame.image.shape


def test_live_errors(live_server, kitti_frame):
    with GroundingClient(live_server.url, api_key="wrong-key", max_retries=0) as client:
        with pytest.raises(Unauthorized) as info:
            client.ground(kitti_frame.image_path, text="the car")
        assert info.value.request_id
    with GroundingClient(live_server.url, api_key=live_server.api_key) as client:
        with pytest.raises(ValidationFailed) as info:
            client.ground(kitti_frame.image_path, {"fx": -1, "fy": 1, "cx": 1, "cy": 1}, text="x")
        assert info.value.errors
        with pytest.raises(ValidationFailed):  # box outside the image
            client.ground(kitti_frame.image_path, text="x", box=(0, 0, 5000, 10))
        with pytest.raises((BadRequest, UnsupportedMediaType)):
            client.ground(b"\x89PNG\r\n\x1a\n" + b"\x00" * 64, text="x")


def test_live_async_and_unreachable(live_server, kitti_frame):
    async def run() -> GroundingResult:
        async with AsyncGroundingClient(live_server.url, api_key=live_server.api_key) as client:
            assert await client.ready()
            return await client.ground(kitti_frame.image_path, text="the car")

    result = asyncio.run(run())
    assert result.response.camera.source == "default_fov" and result.detections
    port = free_port()  # nothing listens there
    waits: list[float] = []
    client = GroundingClient(f"http://127.0.0.1:{port}", max_retries=1, sleep=waits.append)
    with client, pytest.raises(ConnectionFailed):
        client.health()
    assert len(waits) == 1


# --------------------------------------------------------------------------- chat (live)


def test_chat_url():
    assert chat_url("http://h:8000") == "ws://h:8000/chat"
    assert chat_url("https://h/api/") == "wss://h/api/chat"
    assert chat_url("ws://h:1/chat") == "ws://h:1/chat"
    with pytest.raises(ValueError, match="ws"):
        chat_url("ftp://h")


def test_live_chat_streams_an_answer_with_history(live_server, kitti_frame):
    async def run() -> tuple[list, list, list]:
        async with ChatSession(live_server.url, api_key=live_server.api_key) as chat:
            camera = await chat.set_image(kitti_frame.image_path, kitti_frame.K.numpy())
            assert camera.source == "provided" and camera.fx == pytest.approx(721.5377)
            assert chat.session["model"].startswith("llmi3d-")
            events = [event async for event in chat.ask("How far away is the car?")]
            # an abandoned stream does not block the next question (no 409)
            async for _ in chat.ask("And the cyclist?"):
                break
            events2 = [event async for event in chat.ask("Which car is nearest?")]
            # cancel while streaming: the stream still ends with one Done
            assert await chat.cancel() is False  # nothing is streaming
            turns = len(chat.history)
            stopped = []
            async for event in chat.ask("Describe the scene."):
                stopped.append(event)
                if len(stopped) == 1:
                    assert await chat.cancel() is True
            assert isinstance(stopped[-1], Done)
            assert stopped[-1].status in ("cancelled", "completed")  # a race with a tiny model
            assert len(chat.history) == turns + (stopped[-1].status == "completed")
            boxes = await chat.ground("the car")
            assert await chat.ping() >= 0
            return events, events2, list(chat.history), boxes

    events, events2, history, boxes = asyncio.run(run())
    assert isinstance(events[-1], Done) and events[-1].status == "completed"
    deltas = "".join(e.text for e in events if isinstance(e, TextDelta))
    assert deltas == events[-1].answer
    assert all(isinstance(e, TextDelta) for e in events[:-2])
    # the 3D Query decodes the box after the answer (a capped answer still gets its <pos>)
    assert isinstance(events[-2], DetectionEvent)
    assert np.isfinite(events[-2].detection.depth)
    assert isinstance(events2[-1], Done)
    questions = [q for q, _ in history]
    assert questions[0] == "How far away is the car?" and "Which car is nearest?" in questions
    assert len(boxes) == 1 and boxes[0].corners_3d is not None and len(boxes[0].corners_2d) == 8


def test_live_chat_errors(live_server, kitti_frame):
    async def wrong_key() -> None:
        async with ChatSession(live_server.url, api_key="nope"):
            pass

    with pytest.raises(Unauthorized):
        asyncio.run(wrong_key())

    async def misuse() -> None:
        async with ChatSession(live_server.url, api_key=live_server.api_key) as chat:
            with pytest.raises(BadRequest):  # no image yet
                async for _ in chat.ask("what is this?"):
                    pass
            await chat.set_image(kitti_frame.image_path)
            with pytest.raises(ValidationFailed):  # the box is outside the image
                async for _ in chat.ask("this?", box=(0, 0, 9000, 10)):
                    pass
            with pytest.raises(ValueError):
                async for _ in chat.ask("   "):
                    pass
            # the session survived its errors
            events = [event async for event in chat.ask("what is this?")]
            assert isinstance(events[-1], Done)

    asyncio.run(misuse())

    async def unreachable() -> None:
        port = free_port()  # nothing listens there
        async with ChatSession(f"http://127.0.0.1:{port}", open_timeout=2):
            pass

    with pytest.raises(ConnectionFailed):
        asyncio.run(unreachable())
