"""The service audit, rerun: schema-driven cases (schemathesis) and hostile cases against a real
``llmi3d serve``; counts every status, and every 5xx (or WebSocket 1011) with its case.

Schema-driven: every operation in the server's own ``/openapi.json`` (``/ground`` publishes
its JSON and multipart bodies, ``/v1/chat/completions`` its chat body), ``--examples`` cases
each in schemathesis' positive and negative modes. Hostile: hand-made requests in the style of
``tests/service/test_audit.py`` and ``test_hostile.py`` (degenerate cameras and prompts, bad
charsets, crafted and truncated images, decompression bombs, bad multipart, SSRF URLs, OpenAI
conversations, heads and bodies that break HTTP/1.1) and WebSocket frames.

    .venv/bin/python bench/audit.py --examples 100      # -> bench/results/audit.json

Target: 0 x 5xx. Needs the ``bench`` extra (schemathesis).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import collections
import contextlib
import json
import os
import socket
import struct
import sys
import tempfile
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import cv2
import httpx
import numpy as np
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parent))

import batching  # bench/batching.py: starts `llmi3d serve`

ROOT = batching.ROOT


# ---- tally -----------------------------------------------------------------------------------


class Tally:
    """Statuses of one family of cases; the cases that got a server error, kept."""

    def __init__(self, keep_cases: bool = False) -> None:
        self.statuses: collections.Counter[str] = collections.Counter()
        self.failures: list[dict[str, Any]] = []
        self.cases: dict[str, str] | None = {} if keep_cases else None

    def add(self, name: str, status: int | str, detail: str = "") -> None:
        self.statuses[str(status)] += 1
        if self.cases is not None:
            self.cases[name] = str(status)
        server_error = isinstance(status, int) and status >= 500 and status not in (503, 504)
        if server_error or status in ("1011", "transport error"):
            self.failures.append({"case": name, "status": status, "detail": detail[:300]})

    def summary(self) -> dict[str, Any]:
        server_errors = sum(
            n for status, n in self.statuses.items() if status.isdigit() and int(status) >= 500
        )
        return {
            "cases": sum(self.statuses.values()),
            "5xx": server_errors,
            "5xx_other_than_503_504": len(
                [f for f in self.failures if isinstance(f["status"], int)]
            ),
            "ws_1011": self.statuses.get("1011", 0),
            "transport_errors": self.statuses.get("transport error", 0),
            "by_status": dict(sorted(self.statuses.items())),
            "failures": self.failures[:50],
            **({"by_case": self.cases} if self.cases is not None else {}),
        }


# ---- schema-driven cases ---------------------------------------------------------------------


def schema_cases(base: str, examples: int, tally: Tally) -> dict[str, int]:
    """schemathesis over every operation of ``/openapi.json``; cases per operation and mode."""
    import schemathesis
    from schemathesis import GenerationMode

    raw = httpx.get(f"{base}/openapi.json", timeout=30).json()
    schema = schemathesis.openapi.from_dict(raw)
    per_operation: dict[str, int] = {}
    for result in schema.get_all_operations():
        operation = result.ok()
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            name = f"{operation.label} [{mode.value}]"
            per_operation[name] = run_operation(operation, mode, name, base, examples, tally)
            log(f"schema {name}: {per_operation[name]} cases")
    return per_operation


def run_operation(
    operation: Any, mode: Any, name: str, base: str, examples: int, tally: Tally
) -> int:
    import hypothesis

    count = 0

    @hypothesis.settings(
        max_examples=examples,
        deadline=None,
        database=None,
        derandomize=True,
        suppress_health_check=list(hypothesis.HealthCheck),
        phases=[hypothesis.Phase.explicit, hypothesis.Phase.generate],
    )
    @hypothesis.given(case=operation.as_strategy(generation_mode=mode))
    def run(case: Any) -> None:
        nonlocal count
        count += 1
        try:
            response = case.call(base_url=base, timeout=60)
        except Exception as exc:  # the server hung up or never answered
            tally.add(name, "transport error", f"{type(exc).__name__}: {exc}")
            return
        tally.add(name, response.status_code, response.text)

    with contextlib.suppress(hypothesis.errors.Unsatisfiable):  # nothing to make invalid
        run()
    return count


# ---- hostile cases: images -------------------------------------------------------------------


def png(width: int, height: int) -> bytes:
    return cv2.imencode(".png", np.full((height, width, 3), 120, np.uint8))[1].tobytes()


def jpeg(width: int, height: int) -> bytes:
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", image)[1].tobytes()


def crafted_png(width: int, height: int, rows: int | None = None) -> bytes:
    """A grey PNG whose header says ``width x height``; ``rows`` rows of data (all: a bomb)."""

    def chunk(kind: bytes, payload: bytes) -> bytes:
        crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    raw = (b"\x00" + b"\x00" * width) * (height if rows is None else rows)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


def url_of(data: bytes, media: str = "image/png") -> str:
    return f"data:{media};base64,{base64.b64encode(data).decode()}"


SMALL = url_of(png(64, 48))


def ground(image: str = SMALL, **changes: Any) -> dict[str, Any]:
    body: dict[str, Any] = {"image": image, "prompt": {"text": "the car"}}
    body.update(changes)
    return body


def json_cases() -> Iterator[tuple[str, Any]]:
    """(name, JSON body) for POST /ground."""
    for fov in (0, -1, 1e-322, 5e-324, 1e-300, 1e-9, 179.999999, 180, 1e308):
        yield f"fov_deg={fov}", ground(camera={"fov_deg": fov})
    for fx in (0, -1, 1e-322, 1e308, 5e-324):
        yield f"fx={fx}", ground(camera={"fx": fx, "fy": fx, "cx": 32, "cy": 24})
    yield "cx far outside", ground(camera={"fx": 500, "fy": 500, "cx": 1e300, "cy": -1e300})
    yield "camera strings", ground(camera={"fx": "500", "fy": "x", "cx": None, "cy": []})
    yield (
        "camera both K and fov",
        ground(camera={"fx": 500, "fy": 500, "cx": 1, "cy": 1, "fov_deg": 60}),
    )
    for plane in ([0, 0, 0, 0], [0, -1, 0, 1e308], [1e-320, 0, 0, 1], [0, -1, 0], ["a", 0, 0, 1]):
        yield f"ground_plane={plane}", ground(camera={"fov_deg": 60, "ground_plane": plane})
    for point in ([0, False], [True, 1], [-1, -1], [1e308, 0], [64, 48], [], [1, 2, 3]):
        yield f"point_2d={point}", ground(prompt={"text": "x", "point_2d": point})
    for box in ([10, 10, 5, 5], [0, 0, 0, 0], [-10, -10, 1e9, 1e9], [0, 0, 64, 48], [1, 2, 3]):
        yield f"box_2d={box}", ground(prompt={"text": "x", "box_2d": box})
    yield "prompt empty", ground(prompt={"text": ""})
    yield "prompt spaces", ground(prompt={"text": "   \n\t"})
    yield "prompt 100k", ground(prompt={"text": "a" * 100_000})
    yield "prompt NUL", ground(prompt={"text": "car\x00car"})
    yield "prompt lone surrogate", ground(prompt={"text": "\ud800"})
    yield (
        "prompt emoji+RTL",
        ground(prompt={"text": "\U0001f697 \u202e\u0627\u0644\u0633\u064a\u0627\u0631\u0629"}),
    )
    yield "prompt 4-byte chars at the limit", ground(prompt={"text": "\U0001f697" * 1999})
    yield "prompt missing", {"image": SMALL}
    yield "prompt not an object", ground(prompt="the car")
    yield "task unknown", ground(task="segment")
    yield (
        "task vqa with a box",
        ground(task="vqa", prompt={"text": "what?", "box_2d": [1, 1, 9, 9]}),
    )
    yield "include unknown", ground(include=["everything"])
    yield "include repeated", ground(include=["corners_3d"] * 50)
    yield "extra field", ground(extra="x")
    yield "image missing", {"prompt": {"text": "car"}}
    yield "image null", ground(image=None)
    yield "image number", ground(image=12)
    yield "image empty", ground(image="")
    yield "image http URL (disabled)", ground(image="http://127.0.0.1:1/metrics")
    yield "image file URL", ground(image="file:///etc/passwd")
    yield "image bad base64", ground(image="data:image/png;base64,!!!!")
    yield "image base64 of text", ground(image=url_of(b"hello world", "image/png"))
    yield "image text media", ground(image=url_of(png(8, 8), "text/plain"))
    yield "image no base64 marker", ground(image="data:image/png," + "A" * 100)
    yield "image truncated PNG", ground(image=url_of(png(64, 48)[:60]))
    yield "image truncated JPEG", ground(image=url_of(jpeg(64, 48)[:200], "image/jpeg"))
    yield "image 1x1", ground(image=url_of(png(1, 1)))
    yield "image 1x16000", ground(image=url_of(crafted_png(1, 16000)))
    yield "image 16000x1", ground(image=url_of(crafted_png(16000, 1)))
    yield "image 6000x6000 bomb", ground(image=url_of(crafted_png(6000, 6000)))
    yield "image header 100000x100000", ground(image=url_of(crafted_png(100000, 100000, rows=1)))
    yield "image header 0x0", ground(image=url_of(crafted_png(0, 0, rows=0)))
    yield "image GIF", ground(image=url_of(b"GIF89a" + b"\x00" * 64, "image/gif"))
    yield "body null", None
    yield "body list", [ground()]
    yield "body string", "x"
    yield "body deep nesting", json.loads("[" * 500 + "]" * 500)


def raw_cases() -> Iterator[tuple[str, bytes, str]]:
    """(name, raw body, content type) for POST /ground."""
    good = json.dumps(ground()).encode()
    yield "empty body", b"", "application/json"
    yield "not JSON", b"{not json", "application/json"
    yield (
        "NaN literal",
        b'{"image": "x", "prompt": {"text": "a"}, "camera": {"fov_deg": NaN}}',
        "application/json",
    )
    yield (
        "Infinity literal",
        b'{"image": "x", "prompt": {"text": "a"}, "camera": {"fov_deg": Infinity}}',
        "application/json",
    )
    yield (
        "1e999",
        json.dumps(ground(camera={"fov_deg": 1}))
        .replace('"fov_deg": 1', '"fov_deg": 1e999')
        .encode(),
        "application/json",
    )
    yield "nesting 100k", b"[" * 100_000 + b"]" * 100_000, "application/json"
    yield (
        "latin-1 charset",
        json.dumps(ground(prompt={"text": "caf\u00e9"}), ensure_ascii=False).encode("latin-1"),
        "application/json; charset=latin-1",
    )
    yield (
        "utf-16 charset",
        json.dumps(ground()).encode("utf-16"),
        "application/json; charset=utf-16",
    )
    yield "unknown charset", good, "application/json; charset=x-no-such"
    yield "invalid UTF-8", b'{"image": "\xff\xfe", "prompt": {"text": "a"}}', "application/json"
    yield "text/plain", good, "text/plain"
    yield "no content type", good, ""
    yield "form urlencoded", b"image=x&prompt=car", "application/x-www-form-urlencoded"
    yield "multipart no boundary", good, "multipart/form-data"
    yield "multipart garbage", b"--xx\r\ngarbage", "multipart/form-data; boundary=xx"
    part = (
        b'--b\r\nContent-Disposition: form-data; name="request"\r\n\r\n'
        b'{"prompt": {"text": "car"}}\r\n'
    )
    image = (
        b'--b\r\nContent-Disposition: form-data; name="image"; filename="a.png"\r\n'
        b"Content-Type: image/png\r\n\r\n"
    )
    yield "multipart no image", part + b"--b--\r\n", "multipart/form-data; boundary=b"
    yield (
        "multipart truncated image",
        part + image + png(64, 48)[:50] + b"\r\n--b--\r\n",
        "multipart/form-data; boundary=b",
    )
    yield (
        "multipart bomb",
        part + image + crafted_png(6000, 6000) + b"\r\n--b--\r\n",
        "multipart/form-data; boundary=b",
    )
    yield "multipart unterminated", part + image + png(8, 8), "multipart/form-data; boundary=b"


def openai_cases() -> Iterator[tuple[str, Any]]:
    """(name, JSON body) for POST /v1/chat/completions."""

    def user(text: str = "how far is the car?", image: str | None = SMALL) -> dict[str, Any]:
        parts: list[dict[str, Any]] = [{"type": "text", "text": text}]
        if image is not None:
            parts.append({"type": "image_url", "image_url": {"url": image}})
        return {"role": "user", "content": parts}

    yield "no messages", {"messages": []}
    yield "65 messages", {"messages": [user()] * 65}
    yield "only system", {"messages": [{"role": "system", "content": "hi"}]}
    yield "unknown role", {"messages": [{"role": "robot", "content": "hi"}]}
    yield "no image", {"messages": [user(image=None)]}
    yield "ends with assistant", {"messages": [user(), {"role": "assistant", "content": "5 m"}]}
    yield "assistant first", {"messages": [{"role": "assistant", "content": "x"}, user()]}
    yield (
        "multi-turn",
        {"messages": [user(), {"role": "assistant", "content": "5 m"}, user("and now?", None)]},
    )
    yield "unknown part", {"messages": [{"role": "user", "content": [{"type": "audio"}]}]}
    yield "http image", {"messages": [user(image="http://169.254.169.254/")]}
    yield "bomb image", {"messages": [user(image=url_of(crafted_png(6000, 6000)))]}
    yield "stream string", {"messages": [user()], "stream": "yes"}
    yield "bad camera", {"messages": [user()], "llmi3d": {"camera": {"fov_deg": 1e-322}}}
    yield "bad point", {"messages": [user()], "llmi3d": {"point_2d": [0, False]}}
    yield "unknown extension", {"messages": [user()], "llmi3d": {"nope": 1}}
    yield "stream bomb", {"messages": [user(image=url_of(crafted_png(6000, 6000)))], "stream": True}
    yield "stream empty text", {"messages": [user(text="")], "stream": True}


def other_requests() -> Iterator[tuple[str, str, str]]:
    """(name, method, path) of requests to other routes."""
    for method in ("GET", "PUT", "DELETE", "PATCH", "OPTIONS", "HEAD"):
        yield f"{method} /ground", method, "/ground"
    for path in ("/", "/nope", "/health/live", "/health/ready", "/metrics", "/v1/models",
                 "/v1/chat/completions", "/openapi.json", "/docs", "/%00", "/..%2f..%2fetc",
                 "/ground?api_key=x", "/" + "a" * 8000):  # fmt: skip
        yield f"GET {path[:40]}", "GET", path


POST_JSON = b"POST /ground HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"


def head_cases() -> Iterator[tuple[str, bytes]]:
    """(name, raw bytes) sent on a fresh connection."""
    yield "not HTTP", b"NOT HTTP AT ALL\r\n\r\n"
    yield "HTTP/2 preface", b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"
    yield "HTTP/0.9", b"GET /\r\n"
    yield (
        "header 64 KB",
        b"GET /health/live HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 65536 + b"\r\n\r\n",
    )
    yield (
        "5000 headers",
        b"GET /health/live HTTP/1.1\r\nHost: x\r\n"
        + b"".join(b"X-%d: 1\r\n" % i for i in range(5000))
        + b"\r\n",
    )
    yield "NUL in header", b"GET /health/live HTTP/1.1\r\nHost: x\r\nX-A: a\x00b\r\n\r\n"
    yield (
        "negative length",
        POST_JSON + b"Content-Length: -1\r\n\r\n{}",
    )
    yield (
        "two lengths",
        POST_JSON + b"Content-Length: 2\r\nContent-Length: 5\r\n\r\n{}",
    )
    yield (
        "bad chunk",
        POST_JSON + b"Transfer-Encoding: chunked\r\n\r\nZZ\r\n{}\r\n0\r\n\r\n",
    )
    yield (
        "length larger than body",
        POST_JSON + b"Content-Length: 10\r\nConnection: close\r\n\r\n{}",
    )
    yield (
        "huge length",
        POST_JSON + b"Content-Length: 99999999999\r\n\r\n{}",
    )
    yield (
        "smuggling CL.TE",
        b"POST /ground HTTP/1.1\r\nHost: x\r\nContent-Length: 4\r\nTransfer-Encoding: chunked\r\n"
        b"\r\n0\r\n\r\nGET /metrics HTTP/1.1\r\nHost: x\r\n\r\n",
    )


def raw_status(base: str, data: bytes, timeout: float = 20.0) -> int | str:
    """Send ``data``, read the status line; ``"closed"`` if the server hung up without one."""
    url = urlparse(base)
    with socket.create_connection((url.hostname, url.port), timeout=timeout) as sock:
        with contextlib.suppress(OSError):
            sock.sendall(data)
        with contextlib.suppress(OSError):
            sock.shutdown(socket.SHUT_WR)
        received = b""
        with contextlib.suppress(OSError):
            while b"\r\n" not in received:
                chunk = sock.recv(4096)
                if not chunk:
                    break
                received += chunk
    if not received.startswith(b"HTTP/"):
        return "closed"
    return int(received.split()[1])


def hostile_http(base: str, tally: Tally) -> None:
    with httpx.Client(base_url=base, timeout=120) as client:

        def record(name: str, send: Callable[[], httpx.Response]) -> None:
            try:
                response = send()
            except httpx.HTTPError as exc:
                tally.add(name, "transport error", f"{type(exc).__name__}: {exc}")
                return
            tally.add(name, response.status_code, response.text)

        for name, body in json_cases():
            content = json.dumps(body, allow_nan=True).encode("utf-8", "surrogatepass")
            headers = {"content-type": "application/json"}
            record(
                f"/ground json: {name}",
                lambda c=content, h=headers: client.post("/ground", content=c, headers=h),
            )
        for name, raw, ctype in raw_cases():
            headers = {"content-type": ctype} if ctype else {}
            record(
                f"/ground raw: {name}",
                lambda r=raw, h=headers: client.post("/ground", content=r, headers=h),
            )
        for name, body in openai_cases():
            record(f"/v1: {name}", lambda b=body: client.post("/v1/chat/completions", json=b))
        for name, method, path in other_requests():
            record(name, lambda m=method, p=path: client.request(m, p))
    for name, data in head_cases():
        try:
            status = raw_status(base, data)
        except OSError as exc:
            status, data = "closed", str(exc).encode()
        tally.add(f"raw: {name}", status if status != "closed" else "closed")


async def hostile_ws(base: str, tally: Tally) -> None:
    url = base.replace("http://", "ws://") + "/chat"
    tiny_camera = {"fov_deg": 1e-322}
    cases: list[tuple[str, list[str | bytes]]] = [
        ("invalid JSON", ["{nope"]),
        ("binary frame", [b"\x00\x01"]),
        ("JSON list", ["[]"]),
        ("unknown type", [json.dumps({"type": "rm -rf"})]),
        ("no type", [json.dumps({"text": "x"})]),
        ("chat before image", [json.dumps({"type": "chat.message", "text": "hi"})]),
        (
            "update tiny fov",
            [json.dumps({"type": "session.update", "image": SMALL, "camera": tiny_camera})],
        ),
        (
            "update bad image",
            [json.dumps({"type": "session.update", "image": "data:image/png;base64,AAAA"})],
        ),
        (
            "update bomb",
            [json.dumps({"type": "session.update", "image": url_of(crafted_png(6000, 6000))})],
        ),
        ("update camera only", [json.dumps({"type": "session.update", "camera": {"fov_deg": 60}})]),
        (
            "ground bad point",
            [
                json.dumps(
                    {
                        "type": "ground.request",
                        "image": SMALL,
                        "prompt": {"text": "x", "point_2d": [0, False]},
                    }
                )
            ],
        ),
        (
            "ground tiny fov",
            [
                json.dumps(
                    {
                        "type": "ground.request",
                        "image": SMALL,
                        "camera": tiny_camera,
                        "prompt": {"text": "x"},
                    }
                )
            ],
        ),
        ("cancel unknown", [json.dumps({"type": "request.cancel", "request_id": "zz"})]),
        ("huge request id", [json.dumps({"type": "ping", "request_id": "x" * 100_000})]),
        (
            "same id twice",
            [
                json.dumps({"type": "session.update", "image": SMALL}),
                *[
                    json.dumps(
                        {"type": "ground.request", "request_id": "1", "prompt": {"text": "x"}}
                    )
                ]
                * 2,
            ],
        ),
        (
            "chat twice",
            [
                json.dumps({"type": "session.update", "image": SMALL}),
                *[json.dumps({"type": "chat.message", "text": "hi"})] * 2,
            ],
        ),
        (
            "chat then cancel",
            [
                json.dumps({"type": "session.update", "image": SMALL}),
                json.dumps({"type": "chat.message", "text": "hi", "request_id": "a"}),
                json.dumps({"type": "request.cancel", "request_id": "a"}),
            ],
        ),
        ("200 pings", [json.dumps({"type": "ping"})] * 200),
        ("deep nesting", ["[" * 100_000 + "]" * 100_000]),
        ("NaN", ['{"type": "session.update", "camera": {"fov_deg": NaN}}']),
    ]
    for name, frames in cases:
        try:
            async with websockets.connect(url, max_size=None) as ws:
                await asyncio.wait_for(ws.recv(), 30)  # session.created
                for frame in frames:
                    await ws.send(frame)
                worst, text = 0, ""
                with contextlib.suppress(TimeoutError):
                    while True:  # what comes back within a short quiet spell
                        reply = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
                        status = int((reply.get("error") or {}).get("status", 0))
                        if status > worst:
                            worst, text = status, json.dumps(reply)
                # an error frame of 5xx counts as one; else the session is still open
                tally.add(f"ws: {name}", worst if worst >= 500 else "open", text)
        except websockets.ConnectionClosed as exc:
            code = exc.rcvd.code if exc.rcvd is not None else "closed"
            tally.add(f"ws: {name}", str(code) if code != 1009 else "1009")
        except Exception as exc:
            tally.add(f"ws: {name}", "transport error", f"{type(exc).__name__}: {exc}")


# ---- main ------------------------------------------------------------------------------------


def log(message: str) -> None:
    print(f"[audit {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--model", default="tiny", help="the served model (the audit is of the service)"
    )
    parser.add_argument(
        "--examples", type=int, default=100, help="schema cases per operation and mode"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "audit.json")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    started = time.monotonic()
    with tempfile.TemporaryDirectory() as logs:
        server = batching.start_ours(args.model, 8, 5.0, 1, Path(logs))
        try:
            schema, hostile = Tally(), Tally(keep_cases=True)
            per_operation = schema_cases(server.base, args.examples, schema)
            hostile_http(server.base, hostile)
            asyncio.run(hostile_ws(server.base, hostile))
            still = httpx.post(
                server.base + "/ground", json=ground(), timeout=60
            ).status_code  # the server still serves after it all
        finally:
            server.stop()
    results = {
        "plan": {"model": args.model, "examples_per_operation_and_mode": args.examples},
        "machine": {"cpus": os.cpu_count(), "load_average": list(os.getloadavg())},
        "seconds": round(time.monotonic() - started, 1),
        "schema": {**schema.summary(), "operations": per_operation},
        "hostile": hostile.summary(),
        "serves_afterwards": still,
    }
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    for family in ("schema", "hostile"):
        summary = results[family]
        log(
            f"{family}: {summary['cases']} cases, {summary['5xx']} x 5xx, "
            f"by status {summary['by_status']}"
        )
    log(f"wrote {args.out}")
    return 0 if not schema.failures and not hostile.failures else 1


if __name__ == "__main__":
    raise SystemExit(main())
