"""Hostile input against a real server (DESIGN section 4: nothing a client sends gives a 500).

Each case asserts the exact status and the problem+json shape. The last tests check that the
server still answers normally afterwards and that /metrics counted the errors by status.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Callable
from typing import Any
from urllib.parse import urlparse

import cv2
import numpy as np
import pytest
from servicekit import KITTI_K, assert_problem, crafted_png, data_url, metric_samples

Body = dict[str, Any]


def small_png() -> bytes:
    ok, data = cv2.imencode(".png", np.full((40, 60, 3), 127, np.uint8))
    assert ok
    return data.tobytes()


def jpeg(width: int = 64, height: int = 48) -> bytes:
    image = np.random.default_rng(1).integers(0, 255, (height, width, 3), dtype=np.uint8)
    ok, data = cv2.imencode(".jpg", image)
    assert ok
    return data.tobytes()


def body(image: str | None = None, **changes: Any) -> Body:
    base: Body = {"image": image or data_url(small_png()), "prompt": {"text": "the car"}}
    base.update(changes)
    return base


def with_camera(**camera: Any) -> Body:
    return body(camera={**{"fx": 50.0, "fy": 50.0, "cx": 30.0, "cy": 20.0}, **camera})


def with_prompt(**prompt: Any) -> Body:
    return body(prompt={"text": "the car", **prompt})


# (name, JSON body, expected status, a word the detail or errors must contain)
JSON_CASES: list[tuple[str, Callable[[], Body], int, str]] = [
    ("undecodable bytes", lambda: body(data_url(b"\x89PNG\r\n\x1a\n" + b"\x00" * 40)), 400, "PNG"),
    ("random bytes", lambda: body(data_url(np.random.default_rng(0).bytes(500))), 400, "JPEG"),
    ("truncated jpeg", lambda: body(data_url(jpeg()[:300], "image/jpeg")), 400, "truncated"),
    ("truncated png", lambda: body(data_url(small_png()[:-30])), 400, "decoded"),
    ("0x0 png header", lambda: body(data_url(crafted_png(0, 0, rows=0))), 400, "empty"),
    (
        "huge dimension header",
        lambda: body(data_url(crafted_png(100_000, 100_000, rows=1))),
        413,
        "pixels",
    ),
    ("decompression bomb", lambda: body(data_url(crafted_png(7000, 7000))), 413, "pixels"),
    (
        "jpeg header claiming 65535x65535",
        lambda: body(data_url(_jpeg_with_size(65535, 65535), "image/jpeg")),
        413,
        "pixels",
    ),
    ("gif", lambda: body(data_url(b"GIF89a" + bytes(30), "image/gif")), 415, "gif"),
    ("non-image data url", lambda: body("data:text/html;base64,PGh0bWw+"), 415, "text/html"),
    ("invalid base64", lambda: body("data:image/png;base64,@@@not*base64@@@"), 400, "base64"),
    ("not a data url", lambda: body("data:image/png,rawbytes"), 400, "data URL"),
    ("empty image", lambda: {**body(), "image": ""}, 422, "image"),
    ("image url (disabled)", lambda: body("https://example.com/a.png"), 400, "disabled"),
    ("NaN focal", lambda: with_camera(fx=float("nan")), 422, "finite"),
    ("inf focal", lambda: with_camera(fy=float("inf")), 422, "finite"),
    ("negative focal", lambda: with_camera(fx=-50.0), 422, "greater than 0"),
    ("zero focal", lambda: with_camera(fy=0.0), 422, "greater than 0"),
    ("tiny focal", lambda: with_camera(fx=1e-9, fy=1e-9), 422, "implausible"),
    ("principal point far outside", lambda: with_camera(cx=1e6), 422, "outside"),
    ("partial pinhole", lambda: body(camera={"fx": 50.0}), 422, "all be given"),
    (
        "two camera forms",
        lambda: body(camera={"fov_deg": 60, "K": [[1, 0, 0]] * 3}),
        422,
        "exactly one",
    ),
    ("K not 3x3", lambda: body(camera={"K": [[1, 0], [0, 1]]}), 422, "camera"),
    ("box x2 < x1", lambda: with_prompt(box_2d=[30, 5, 10, 25]), 422, "x1 < x2"),
    ("degenerate box", lambda: with_prompt(box_2d=[10, 5, 10, 25]), 422, "x1 < x2"),
    ("box outside the image", lambda: with_prompt(box_2d=[10, 5, 70, 25]), 422, "inside"),
    ("negative box", lambda: with_prompt(box_2d=[-5, 5, 10, 25]), 422, "inside"),
    ("box with 3 numbers", lambda: with_prompt(box_2d=[1, 2, 3]), 422, "box_2d"),
    ("point outside", lambda: with_prompt(point_2d=[61, 10]), 422, "inside"),
    ("NaN point", lambda: with_prompt(point_2d=[float("nan"), 10]), 422, "finite"),
    ("empty text", lambda: with_prompt(text=""), 422, "at least 1"),
    ("blank text", lambda: with_prompt(text="   \n"), 422, "blank"),
    ("100 kB text", lambda: with_prompt(text="a" * 100_000), 413, "limit"),
    ("text as a number", lambda: with_prompt(text=5), 422, "string"),
    ("unknown top-level field", lambda: body(model="gpt"), 422, "Extra inputs"),
    ("unknown nested field", lambda: with_prompt(colour="red"), 422, "Extra inputs"),
    ("unknown camera field", lambda: with_camera(k1=0.1), 422, "Extra inputs"),
    ("unknown include", lambda: body(include=["everything"]), 422, "include"),
    ("wrong task", lambda: body(task="segment"), 422, "task"),
    ("missing prompt", lambda: {"image": data_url(small_png())}, 422, "prompt"),
    ("json array body", lambda: [1, 2, 3], 422, "object"),  # type: ignore[dict-item, return-value]
]


def _jpeg_with_size(width: int, height: int) -> bytes:
    """A real JPEG whose SOF0 frame header is patched to claim ``width x height``."""
    data = bytearray(jpeg())
    sof = data.find(b"\xff\xc0")
    data[sof + 5 : sof + 9] = height.to_bytes(2, "big") + width.to_bytes(2, "big")
    return bytes(data)


def _json_bytes(payload: Any) -> bytes:
    # allow_nan: the NaN/inf cases must reach the server as the literals NaN / Infinity
    return json.dumps(payload, allow_nan=True).encode()


@pytest.mark.parametrize(
    ("name", "make", "status", "word"), JSON_CASES, ids=[c[0] for c in JSON_CASES]
)
def test_hostile_json(live_server, name, make, status, word):
    with live_server.client() as client:
        r = client.post(
            "/ground", content=_json_bytes(make()), headers={"content-type": "application/json"}
        )
    problem = assert_problem(r, status)
    said = problem["detail"] + json.dumps(problem.get("errors", []))
    assert word.lower() in said.lower(), problem


RAW_CASES: list[tuple[str, bytes, str, int, str]] = [
    (
        "non-utf8 body",
        b'{"image": "\xff\xfe\xfd", "prompt": {"text": "a"}}',
        "application/json",
        400,
        "JSON",
    ),
    (
        "latin-1 text",
        '{"image": "x", "prompt": {"text": "caf\xe9"}}'.encode("latin-1"),
        "application/json",
        400,
        "JSON",
    ),
    ("not json", b"image=abc&prompt=car", "application/json", 400, "JSON"),
    ("empty body", b"", "application/json", 400, "JSON"),
    (
        "deeply nested json",
        b'{"prompt": {"text": ' + b"[" * 10_000 + b"]" * 10_000 + b"}}",
        "application/json",
        400,
        "recursion",
    ),
    (
        "deeply nested objects",
        b'{"a":' * 10_000 + b"1" + b"}" * 10_000,
        "application/json",
        400,
        "recursion",
    ),
    ("text/plain", b"hello", "text/plain", 415, "text/plain"),
    ("xml", b"<ground/>", "application/xml", 415, "application/xml"),
    ("no content type", b"{}", "", 415, "none"),
    ("multipart without boundary", b"--x\r\n", "multipart/form-data", 400, ""),
]


@pytest.mark.parametrize(
    ("name", "raw", "ctype", "status", "word"), RAW_CASES, ids=[c[0] for c in RAW_CASES]
)
def test_hostile_raw_bodies(live_server, name, raw, ctype, status, word):
    headers = {"content-type": ctype} if ctype else {}
    with live_server.client() as client:
        r = client.post("/ground", content=raw, headers=headers)
    problem = assert_problem(r, status)
    assert word.lower() in problem["detail"].lower(), problem


def test_multipart_missing_image_part(live_server):
    with live_server.client() as client:
        r = client.post(
            "/ground",
            data={"request": json.dumps({"prompt": {"text": "car"}})},
            files={"other": ("x.txt", b"x", "text/plain")},
        )
    problem = assert_problem(r, 422)
    assert {"loc": ["body", "image"], "msg": "Field required", "type": "missing"} in problem[
        "errors"
    ]


def test_multipart_missing_request_part(live_server):
    with live_server.client() as client:
        r = client.post("/ground", files={"image": ("a.png", small_png(), "image/png")})
    problem = assert_problem(r, 422)
    assert problem["errors"][0]["loc"] == ["body", "request"]


def test_multipart_image_sent_as_text_field(live_server):
    request = json.dumps({"prompt": {"text": "car"}})
    with live_server.client() as client:
        r = client.post("/ground", files={"image": (None, "abc"), "request": (None, request)})
    problem = assert_problem(r, 422)
    assert problem["errors"][0]["loc"] == ["body", "image"]


def test_multipart_with_extra_parts(live_server):
    request = json.dumps({"prompt": {"text": "car"}})
    files = {"image": ("a.png", small_png(), "image/png"), "extra": ("b.png", b"x", "image/png")}
    with live_server.client() as client:
        r = client.post("/ground", files=files, data={"request": request})
    problem = assert_problem(r, 422)
    assert problem["errors"] == [
        {
            "loc": ["body", "extra"],
            "msg": "Extra inputs are not permitted",
            "type": "extra_forbidden",
        }
    ]


def test_multipart_with_too_many_parts(live_server):
    files = [("image", ("a.png", small_png(), "image/png"))] * 3
    with live_server.client() as client:
        r = client.post("/ground", files=files, data={"request": "{}"})
    assert_problem(r, 400)  # python-multipart refuses the third file part


def test_multipart_request_part_not_json(live_server):
    with live_server.client() as client:
        r = client.post(
            "/ground",
            files={"image": ("a.png", small_png(), "image/png")},
            data={"request": "prompt=car"},
        )
    assert_problem(r, 400)


def test_body_over_the_limit_is_refused_before_it_is_sent(live_server):
    """A huge Content-Length gets 413 at once; the server does not wait for the body."""
    url = urlparse(live_server.url)
    with socket.create_connection((url.hostname, url.port), timeout=10) as sock:
        sock.sendall(
            b"POST /ground HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 99999999999\r\n\r\n{"
        )
        reply = sock.recv(65536).decode("latin-1")
    head, _, payload = reply.partition("\r\n\r\n")
    assert head.startswith("HTTP/1.1 413"), head
    assert "application/problem+json" in head.lower()
    assert json.loads(payload)["status"] == 413


def test_chunked_body_over_the_limit_is_cut_off(make_app):
    """Without a Content-Length the body is counted as it streams (ASGI, small limit)."""
    import anyio
    import httpx
    from servicekit import asgi_client

    app = make_app(max_image_bytes=2048)  # body limit = 2048 * 4/3 + 64 KiB

    async def chunks():
        for _ in range(200):
            yield b" " * 1024

    async def main() -> httpx.Response:
        async with asgi_client(app) as client:
            return await client.post(
                "/ground", content=chunks(), headers={"content-type": "application/json"}
            )

    assert_problem(anyio.run(main), 413)


def test_image_over_the_byte_limit(make_app, kitti_png):
    """The decoded image bytes have their own limit (multipart carries raw bytes)."""
    import anyio
    from servicekit import asgi_client

    app = make_app(max_image_bytes=100_000)  # the KITTI PNG is 115 kB

    async def main():
        async with asgi_client(app) as client:
            return await client.post(
                "/ground",
                files={"image": ("k.png", kitti_png, "image/png")},
                data={"request": json.dumps({"prompt": {"text": "car"}})},
            )

    problem = assert_problem(anyio.run(main), 413)
    assert "bytes" in problem["detail"]


def test_one_by_one_image_is_served(live_server):
    """The smallest real image is valid input: no crash, a finite box, bbox inside 1x1."""
    _, png = cv2.imencode(".png", np.zeros((1, 1, 3), np.uint8))
    with live_server.client() as client:
        r = client.post("/ground", json=body(data_url(png.tobytes()), include=["corners_2d"]))
    assert r.status_code == 200, r.text
    (det,) = r.json()["detections"]
    assert det["bbox_2d"] is None or all(0 <= v <= 1 for v in det["bbox_2d"])


def test_bomb_is_refused_without_decoding(monkeypatch):
    """The pixel check happens on the header: cv2.imdecode is never reached."""
    import service.images as images
    from service.errors import ProblemError
    from service.settings import Settings

    def explode(*args, **kwargs):
        raise AssertionError("imdecode must not run on a bomb")

    monkeypatch.setattr(images.cv2, "imdecode", explode)
    bomb = crafted_png(30_000, 30_000, rows=1)
    assert len(bomb) < 1000
    with pytest.raises(ProblemError) as info:
        images.decode_image(bomb, Settings())
    assert info.value.status == 413


def test_server_still_serves_and_counted_the_errors(live_server, kitti_url):
    """Runs after the suite (file order): a normal request works, /metrics shows statuses."""
    with live_server.client() as client:
        ok = client.post(
            "/ground", json={"image": kitti_url, "camera": KITTI_K, "prompt": {"text": "the car"}}
        )
        text = client.get("/metrics").text
    assert ok.status_code == 200 and len(ok.json()["detections"]) == 1
    responses = metric_samples(text, "llmi3d_responses_total")
    by_status: dict[str, float] = {}
    for labels, value in responses.items():
        if 'route="/ground"' in labels:
            status = labels.split('status="')[1].split('"')[0]
            by_status[status] = by_status.get(status, 0) + value
    for status in ("200", "400", "413", "415", "422"):
        assert by_status.get(status, 0) >= 1, by_status
    assert "500" not in by_status, by_status
    assert live_server.thread.is_alive() and live_server.app.state.worker.alive


def test_base64_of_a_bomb_is_small(live_server):
    """Twin of the bomb case through HTTP: a < 1 kB request claiming 900 MP gets 413."""
    bomb = data_url(crafted_png(30_000, 30_000, rows=1))
    assert len(bomb) < 1500
    with live_server.client() as client:
        assert_problem(client.post("/ground", json=body(bomb)), 413)


def _grey_alpha_png() -> bytes:
    """A 16-bit grey + alpha PNG (colour type 4), written by hand: OpenCV writes none."""
    import struct
    import zlib

    rng = np.random.default_rng(2)
    rows = rng.integers(0, 65535, (5, 7, 2), dtype=np.uint16).astype(">u2")
    raw = b"".join(b"\x00" + row.tobytes() for row in rows)

    def chunk(kind: bytes, payload: bytes) -> bytes:
        return (
            struct.pack(">I", len(payload))
            + kind
            + payload
            + struct.pack(">I", zlib.crc32(kind + payload))
        )

    header = struct.pack(">IIBBBBB", 7, 5, 16, 4, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


@pytest.mark.parametrize(
    "encoded",
    [
        lambda grey: cv2.imencode(".png", grey)[1].tobytes(),
        lambda grey: cv2.imencode(".png", grey.astype(np.uint16) * 257)[1].tobytes(),
        lambda grey: cv2.imencode(".jpg", grey)[1].tobytes(),
        lambda grey: _grey_alpha_png(),
        lambda grey: cv2.imencode(".png", np.dstack([grey, grey[::-1], 255 - grey]))[1].tobytes(),
    ],
    ids=["grey PNG", "16-bit grey PNG", "grey JPEG", "grey+alpha PNG", "colour PNG"],
)
def test_grey_images_decode_to_the_rgb_opencv_gives(encoded):
    """Grey PNGs and JPEGs decode grey and are expanded here (OpenCV's own expansion peaks at
    ~1.7x the RGB bytes): the same RGB pixels as `IMREAD_COLOR` gives, colour images too."""
    import service.images as images
    from service.settings import Settings

    grey = np.random.default_rng(1).integers(0, 255, (5, 7), dtype=np.uint8)
    data = encoded(grey)
    reference = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    pixels = images.decode_image(data, Settings())
    assert pixels.shape == (5, 7, 3) and pixels.dtype == np.uint8
    np.testing.assert_array_equal(pixels, reference[..., ::-1])
