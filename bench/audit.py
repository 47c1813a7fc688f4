"""The service audit, rerun: schema-driven cases (schemathesis) and hostile cases against a real
``llmi3d serve``; counts every status, and every 5xx (or WebSocket 1011) with its case.

Schema-driven: every operation in the server's own ``/openapi.json`` (``/ground`` publishes
its JSON and multipart bodies, ``/v1/chat/completions`` its chat body), ``--examples`` cases
each in schemathesis' positive and negative modes. Hostile: hand-made requests in the style of
``tests/service/test_audit.py`` and ``test_hostile.py`` (degenerate cameras and prompts, bad
charsets, crafted and truncated images, decompression bombs, bad multipart, SSRF URLs, OpenAI
conversations and their extension fields, header and method abuse, heads and bodies that
break HTTP/1.1) and WebSocket frames (bad JSON, binary and oversized frames, bad cameras and
images in ``session.update``, requests before an image, request ids, ping floods, two sessions
numbering their requests from "1").

Soak (``--soak N``, after the rest, same server): N mixed valid requests (/ground with caption,
box and point prompts and VQA; /v1/chat/completions, some streamed; /chat sessions with
``session.update`` and a question) by ``--soak-concurrency`` closed-loop clients, after a
warm-up; the server's RSS (with its children) sampled every N/40 requests. Every answer must be
200 (or 503, the queue limit, counted). Signals (``--signals``): each sent to a fresh server,
then ``/health/live``: recorded, not a target.

    .venv/bin/python bench/audit.py                     # -> bench/results/audit.json
    .venv/bin/python bench/audit.py --examples 50 --soak 200 --signals ''   # a quick run

Target: 0 x 5xx, every soak request 200, flat RSS. Needs the ``bench`` extra (schemathesis).
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import collections
import contextlib
import json
import os
import signal
import socket
import struct
import sys
import tempfile
import threading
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

from service.settings import Settings

ROOT = batching.ROOT


# ---- tally -----------------------------------------------------------------------------------


class Tally:
    """Statuses of one family of cases; the cases that got a server error, kept."""

    def __init__(self, keep_cases: bool = False, allowed: frozenset[str] | None = None) -> None:
        self.statuses: collections.Counter[str] = collections.Counter()
        self.failures: list[dict[str, Any]] = []
        self.cases: dict[str, str] | None = {} if keep_cases else None
        self.allowed = allowed  # given: every other status is a failure (the soak's 200 / 503)

    def add(self, name: str, status: int | str, detail: str = "") -> None:
        self.statuses[str(status)] += 1
        if self.cases is not None:
            self.cases[name] = str(status)
        server_error = isinstance(status, int) and status >= 500 and status not in (503, 504)
        unexpected = self.allowed is not None and str(status) not in self.allowed
        if server_error or unexpected or status in ("1011", "transport error"):
            self.failures.append({"case": name, "status": status, "detail": detail[:300]})

    def summary(self) -> dict[str, Any]:
        server_errors = sum(
            n
            for status, n in self.statuses.items()
            if len(status) == 3 and status.isdigit() and int(status) >= 500  # not WS close codes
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
    for role in ("tool", "developer", "function", None):
        yield f"only role {role}", {"messages": [{"role": role, "content": "hi"}]}
    yield "role missing", {"messages": [{"content": "hi"}]}
    yield "system then user", {"messages": [{"role": "system", "content": "be brief"}, user()]}
    yield (
        "assistant tool call",
        {
            "messages": [
                user(),
                {
                    "role": "assistant",
                    "content": None,
                    "tool_calls": [
                        {
                            "id": "c1",
                            "type": "function",
                            "function": {"name": "f", "arguments": "{"},
                        }
                    ],
                },
                {"role": "tool", "tool_call_id": "c1", "content": "42"},
                user("and now?", None),
            ]
        },
    )
    yield (
        "tools offered",
        {
            "messages": [user()],
            "tools": [{"type": "function", "function": {"name": "f", "parameters": {}}}],
            "tool_choice": "required",
        },
    )
    for n in (0, 2, -1, 10**6):
        yield f"n={n}", {"messages": [user()], "n": n}
    for field, value in (("max_tokens", 10**12), ("max_tokens", -1), ("max_tokens", "x"),
                         ("max_completion_tokens", 2**63), ("temperature", 1e308),
                         ("temperature", -1), ("top_p", "nan"), ("seed", 2**70),
                         ("logprobs", True), ("stop", ["x"] * 1000),
                         ("response_format", {"type": "json_schema"}),
                         ("stream_options", {"include_usage": True}),
                         ("model", "gpt-4o"), ("model", 123), ("user", "x" * 100_000)):  # fmt: skip
        yield f"{field}={str(value)[:24]}", {"messages": [user()], field: value}
    for url in ("https://example.com/a.png", "ftp://x/a.png", "file:///etc/passwd",
                "javascript:alert(1)", "data:text/plain;base64,aGVsbG8=",
                "data:image/png;base64,", "", "//127.0.0.1/metrics",
                "http://[::ffff:127.0.0.1]/", "http://2130706433/"):  # fmt: skip
        yield f"image_url {url[:32]!r}", {"messages": [user(image=url)]}
    yield (
        "image_url a string",
        {"messages": [{"role": "user", "content": [{"type": "image_url", "image_url": SMALL}]}]},
    )
    yield "two images", {"messages": [{"role": "user", "content": user()["content"] * 2}]}
    yield (
        "image in assistant",
        {"messages": [user(), {"role": "assistant", "content": user()["content"]}, user()]},
    )
    yield "content number", {"messages": [{"role": "user", "content": 5}]}
    yield "content null", {"messages": [{"role": "user", "content": None}]}
    yield "messages object", {"messages": {"role": "user", "content": "x"}}
    yield "64 messages", {"messages": [user()] * 64}
    yield "task ground", {"messages": [user("the car")], "llmi3d": {"task": "ground"}}
    yield (
        "ground degenerate box",
        {"messages": [user("the car")], "llmi3d": {"task": "ground", "box_2d": [5, 5, 5, 5]}},
    )
    yield "include unknown", {"messages": [user()], "llmi3d": {"include": ["all"]}}
    yield (
        "camera fx 0",
        {"messages": [user()], "llmi3d": {"camera": {"fx": 0, "fy": 0, "cx": 1, "cy": 1}}},
    )
    for name, body in (
        ("no messages", {"messages": []}),
        ("bomb", {"messages": [user(image=url_of(crafted_png(100000, 100000, rows=1)))]}),
        ("unknown role", {"messages": [{"role": "robot", "content": "x"}]}),
        ("tool only", {"messages": [{"role": "tool", "content": "x"}]}),
        ("bad camera", {"messages": [user()], "llmi3d": {"camera": {"fov_deg": 5e-324}}}),
        ("http image", {"messages": [user(image="http://127.1/")]}),
        ("100k text", {"messages": [user(text="a" * 100_000)]}),
    ):
        yield f"stream {name}", {**body, "stream": True}


def other_requests() -> Iterator[tuple[str, str, str]]:
    """(name, method, path) of requests to other routes."""
    for method in ("GET", "PUT", "DELETE", "PATCH", "OPTIONS", "HEAD", "TRACE", "PROPFIND"):
        yield f"{method} /ground", method, "/ground"
    for method in ("GET", "PUT", "DELETE"):
        yield f"{method} /v1/chat/completions", method, "/v1/chat/completions"
    for method in ("POST", "DELETE"):
        yield f"{method} /v1/models", method, "/v1/models"
        yield f"{method} /metrics", method, "/metrics"
    yield "POST /chat (no upgrade)", "POST", "/chat"
    yield "GET /chat (no upgrade)", "GET", "/chat"
    yield "HEAD /metrics", "HEAD", "/metrics"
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
    yield "no Host", b"GET /health/live HTTP/1.1\r\n\r\n"
    yield "two Hosts", b"GET /health/live HTTP/1.1\r\nHost: a\r\nHost: b\r\n\r\n"
    yield "absolute URI", b"GET http://x/health/live HTTP/1.1\r\nHost: x\r\n\r\n"
    yield "lowercase method", b"get /health/live HTTP/1.1\r\nHost: x\r\n\r\n"
    yield "unknown method", b"BREW /ground HTTP/1.1\r\nHost: x\r\n\r\n"
    yield "CONNECT", b"CONNECT 127.0.0.1:22 HTTP/1.1\r\nHost: x\r\n\r\n"
    yield "OPTIONS *", b"OPTIONS * HTTP/1.1\r\nHost: x\r\n\r\n"
    yield "HTTP/1.0 no Host", b"GET /health/live HTTP/1.0\r\n\r\n"
    yield "HTTP/9.9", b"GET /health/live HTTP/9.9\r\nHost: x\r\n\r\n"
    yield "obs-fold", b"GET /health/live HTTP/1.1\r\nHost: x\r\nX-A: a\r\n  b\r\n\r\n"
    yield "space in header name", b"GET /health/live HTTP/1.1\r\nHost: x\r\nX A: 1\r\n\r\n"
    yield "no colon", b"GET /health/live HTTP/1.1\r\nHost: x\r\nnocolon\r\n\r\n"
    yield "bare LF", b"GET /health/live HTTP/1.1\nHost: x\n\n"
    yield "Latin-1 header value", b"GET /health/live HTTP/1.1\r\nHost: x\r\nX-A: caf\xe9\r\n\r\n"
    yield (
        "non-UTF-8 API key",
        POST_JSON + b"Authorization: Bearer \xff\xfe\r\nContent-Length: 2\r\n\r\n{}",
    )
    yield "query 100 KB", b"GET /health/live?" + b"a=1&" * 25_000 + b" HTTP/1.1\r\nHost: x\r\n\r\n"
    yield (
        "length smaller than body",
        POST_JSON + b"Content-Length: 1\r\n\r\n{}",
    )
    yield (
        "chunked, huge chunk size",
        POST_JSON + b"Transfer-Encoding: chunked\r\n\r\nFFFFFFFFFFFFFFFF\r\n{}\r\n0\r\n\r\n",
    )
    yield (
        "chunked, no final chunk",
        POST_JSON + b"Transfer-Encoding: chunked\r\nConnection: close\r\n\r\n2\r\n{}\r\n",
    )
    yield (
        "transfer-encoding gzip",
        POST_JSON + b"Transfer-Encoding: gzip\r\n\r\n{}",
    )
    yield (
        "smuggling TE.CL",
        b"POST /ground HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\nContent-Length: 3\r\n"
        b"\r\n8\r\nSMUGGLED\r\n0\r\n\r\n",
    )
    yield (
        "pipelined 50 GETs",
        b"GET /health/live HTTP/1.1\r\nHost: x\r\n\r\n" * 50,
    )
    yield (
        "smuggling CL.TE",
        b"POST /ground HTTP/1.1\r\nHost: x\r\nContent-Length: 4\r\nTransfer-Encoding: chunked\r\n"
        b"\r\n0\r\n\r\nGET /metrics HTTP/1.1\r\nHost: x\r\n\r\n",
    )


def header_requests() -> Iterator[tuple[str, dict[str, str], bytes]]:
    """(name, headers, body) of POST /ground requests whose headers are the attack."""
    good = json.dumps(ground()).encode()
    json_type = {"content-type": "application/json"}
    yield "bearer 8 KB", {**json_type, "authorization": "Bearer " + "k" * 8192}, good
    yield "bearer empty", {**json_type, "authorization": "Bearer"}, good
    yield "basic auth", {**json_type, "authorization": "Basic Zm9vOmJhcg=="}, good
    yield "x-api-key empty", {**json_type, "x-api-key": ""}, good
    yield "charset empty", {"content-type": "application/json; charset="}, good
    yield (
        "content type 500 params",
        {"content-type": "application/json; " + "; ".join(f"p{i}=v" for i in range(500))},
        good,
    )
    yield "content type garbage", {"content-type": ";;;/;;"}, good
    yield "content-encoding gzip (not gzip)", {**json_type, "content-encoding": "gzip"}, good
    yield "content-encoding br", {**json_type, "content-encoding": "br"}, good
    yield "gzip body", {**json_type, "content-encoding": "gzip"}, zlib.compress(good)
    yield "expect 100-continue", {**json_type, "expect": "100-continue"}, good
    yield "expect unknown", {**json_type, "expect": "202-accepted"}, good
    yield "upgrade h2c", {**json_type, "connection": "Upgrade", "upgrade": "h2c"}, good
    yield (
        "upgrade websocket on POST",
        {**json_type, "connection": "Upgrade", "upgrade": "websocket"},
        good,
    )
    yield "accept nothing", {**json_type, "accept": "application/x-nothing"}, good
    yield (
        "x-forwarded-for spoof",
        {**json_type, "x-forwarded-for": ", ".join(["127.0.0.1"] * 500)},
        good,
    )
    yield "x-request-id 8 KB", {**json_type, "x-request-id": "r" * 8192}, good
    yield "range", {**json_type, "range": "bytes=0-1"}, good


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
        for name, headers, content in header_requests():
            record(
                f"/ground headers: {name}",
                lambda h=headers, c=content: client.post("/ground", content=c, headers=h),
            )
    for name, data in head_cases():
        try:
            status = raw_status(base, data)
        except OSError as exc:
            status, data = "closed", str(exc).encode()
        tally.add(f"raw: {name}", status if status != "closed" else "closed")


def frame(kind: str, **fields: Any) -> str:
    return json.dumps({"type": kind, **fields})


def more_ws_cases() -> Iterator[tuple[str, list[str | bytes]]]:
    """(name, frames) of one /chat session each: frames, cameras, prompts, ids, floods."""
    update = frame("session.update", image=SMALL)
    yield "binary 1 MB", [b"\x00" * 1_000_000]
    yield "binary JSON", [update.encode()]
    yield "frame over the limit", ["x" * (28 * 1024 * 1024)]
    for text in (
        "",
        "null",
        "123",
        '"ping"',
        "{}",
        '{"type": null}',
        '{"type": 5}',
        '{"type": ["ping"]}',
        '{"type": "ping"',
        "\ufeff{}",
        '{"type": "ping"}x',
    ):
        yield f"frame {text[:16]!r}", [text]
    for kind in ("session.created", "response.done", "error", "PING", "ping ", "chat", ""):
        yield f"type {kind!r}", [frame(kind)]
    for camera in (
        {"fov_deg": 0},
        {"fov_deg": 180},
        {"fov_deg": "60"},
        {"fov_deg": 5e-324},
        {"fx": -1, "fy": 1, "cx": 1, "cy": 1},
        {"fx": 1e308, "fy": 1e308, "cx": 0, "cy": 0},
        {"fov_deg": 60, "nope": 1},
        {"fov_deg": 60, "ground_plane": [0, 0, 0, 0]},
        [60],
        "60",
    ):
        yield (
            f"update camera {str(camera)[:40]}",
            [frame("session.update", image=SMALL, camera=camera)],
        )
    for image in ("file:///etc/passwd", "http://127.0.0.1:1/", 5, None, "",
                  url_of(png(8, 8), "text/plain"), url_of(crafted_png(100000, 100000, rows=1)),
                  url_of(crafted_png(1, 16000)), url_of(png(64, 48)[:60])):  # fmt: skip
        yield f"update image {str(image)[:32]!r}", [frame("session.update", image=image)]
    yield "update unknown field", [frame("session.update", image=SMALL, nope=1)]
    yield "update twice, camera changed", [update, frame("session.update", camera={"fov_deg": 90})]
    yield "ground before image", [frame("ground.request", prompt={"text": "the car"})]
    yield "chat with box before image", [frame("chat.message", text="x", box_2d=[1, 1, 9, 9])]
    yield "cancel before anything", [frame("request.cancel")]
    for name, fields in (
        ("empty text", {"text": ""}),
        ("100k text", {"text": "a" * 100_000}),
        ("NUL text", {"text": "a\x00b"}),
        ("no text", {}),
        ("bad box", {"text": "x", "box_2d": [9, 9, 1, 1]}),
        ("bad point", {"text": "x", "point_2d": [1e308, 0]}),
        ("box and point", {"text": "x", "box_2d": [1, 1, 9, 9], "point_2d": [2, 2]}),
        ("text a list", {"text": ["x"]}),
    ):
        yield f"chat {name}", [update, frame("chat.message", **fields)]
    for name, rid in (("number", 7), ("empty", ""), ("odd chars", "a b/\u202e\x00"),
                      ("object", {"a": 1})):  # fmt: skip
        yield f"request_id {name}", [update, frame("chat.message", text="hi", request_id=rid)]
    yield (
        "ground id reused after done",
        [update, *[frame("ground.request", request_id="g", prompt={"text": "x"})] * 3],
    )
    yield (
        "cancel twice",
        [
            update,
            frame("chat.message", text="hi", request_id="c"),
            *[frame("request.cancel", request_id="c")] * 2,
        ],
    )
    yield (
        "ground include x50",
        [update, frame("ground.request", prompt={"text": "x"}, include=["corners_2d"] * 50)],
    )
    yield "ground vqa", [update, frame("ground.request", task="vqa", prompt={"text": "what?"})]
    yield (
        "ground own bomb",
        [frame("ground.request", image=url_of(crafted_png(6000, 6000)), prompt={"text": "x"})],
    )
    yield "2000 pings", [frame("ping")] * 2000
    yield (
        "pings while answering",
        [update, frame("chat.message", text="hi"), *[frame("ping")] * 100],
    )
    yield "50 updates", [update] * 50


async def ws_same_id_two_sessions(url: str, tally: Tally) -> None:
    """Two sessions at once, each numbering its requests from "1" (issue 17, item 2)."""

    async def one() -> str:
        async with websockets.connect(url, max_size=None) as ws:
            await asyncio.wait_for(ws.recv(), 30)
            await ws.send(frame("session.update", image=SMALL))
            await ws.send(frame("chat.message", text="hi", request_id="1"))
            while True:
                reply = json.loads(await asyncio.wait_for(ws.recv(), 60))
                if reply["type"] == "error":
                    return str(reply["error"].get("status"))
                if reply["type"] == "response.done" and reply.get("request_id") == "1":
                    return "open"

    try:
        outcomes = await asyncio.gather(one(), one())
        worst = max(outcomes, key=lambda o: int(o) if o.isdigit() else 0)
        tally.add("ws: same id in two sessions", int(worst) if worst.isdigit() else worst)
    except websockets.ConnectionClosed as exc:
        code = exc.rcvd.code if exc.rcvd is not None else "closed"
        tally.add("ws: same id in two sessions", str(code))
    except Exception as exc:
        tally.add("ws: same id in two sessions", "transport error", f"{type(exc).__name__}: {exc}")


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
        *more_ws_cases(),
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
    await ws_same_id_two_sessions(url, tally)


# ---- soak ------------------------------------------------------------------------------------

SOAK_ALLOWED = frozenset({"200", "503"})  # 503: the documented queue limit, counted apart
# One round of the soak's mix: /ground caption, box, point and VQA, OpenAI (one streamed), /chat
SOAK_MIX = (
    ("ground caption",) * 5
    + ("ground box",) * 4
    + ("ground point",) * 4
    + ("ground vqa",)
    + ("openai", "openai", "openai stream")
    + ("chat",) * 3
)
KITTI_BOX = [565.0, 175.0, 617.0, 225.0]


def rss_bytes(pid: int) -> int:
    """Resident memory of ``pid`` and its children (psutil when installed, else /proc)."""
    try:
        import psutil
    except ImportError:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise ProcessLookupError(pid) from None
    process = psutil.Process(pid)
    return sum(p.memory_info().rss for p in (process, *process.children(recursive=True)))


class Soak:
    """Mixed valid requests against one server; statuses per kind and RSS samples."""

    def __init__(self, base: str, pid: int, image: str) -> None:
        self.base, self.pid, self.image = base, pid, image
        self.tally = Tally(allowed=SOAK_ALLOWED)
        self.by_kind: dict[str, collections.Counter[str]] = collections.defaultdict(
            collections.Counter
        )
        self.samples: list[tuple[int, int]] = []  # (requests done, RSS bytes)

    def ground_body(self, kind: str, i: int) -> dict[str, Any]:
        prompt: dict[str, Any] = {"text": f"the car {i % 7}"}
        if kind == "ground box":
            prompt["box_2d"] = [v + i % 5 for v in KITTI_BOX]
        elif kind == "ground point":
            prompt["point_2d"] = [590.0 + i % 9, 200.0]
        body = {"image": self.image, "camera": batching.KITTI_CAMERA, "prompt": prompt}
        if kind == "ground vqa":
            body.update(task="vqa", prompt={"text": f"{batching.QUESTION} ({i})"})
        return body

    def openai_body(self, i: int, stream: bool) -> dict[str, Any]:
        content = [
            {"type": "text", "text": f"how far is the car? ({i})"},
            {"type": "image_url", "image_url": {"url": self.image}},
        ]
        return {
            "messages": [{"role": "user", "content": content}],
            "stream": stream,
            "llmi3d": {"camera": batching.KITTI_CAMERA},
        }

    async def one(self, http: httpx.AsyncClient, i: int) -> tuple[str, int | str, str]:
        kind = SOAK_MIX[i % len(SOAK_MIX)]
        if kind.startswith("ground"):
            response = await http.post("/ground", json=self.ground_body(kind, i))
            return kind, response.status_code, response.text
        if kind.startswith("openai"):
            stream = kind == "openai stream"
            body = self.openai_body(i, stream)
            if not stream:
                response = await http.post("/v1/chat/completions", json=body)
                return kind, response.status_code, response.text
            async with http.stream("POST", "/v1/chat/completions", json=body) as response:
                events = [line async for line in response.aiter_lines() if line]
            ended = bool(events) and events[-1] == "data: [DONE]"  # else an error event
            status = response.status_code if ended else "stream error"
            return kind, status, "\n".join(events[-2:])
        return kind, *await self.chat(i)

    async def chat(self, i: int) -> tuple[int | str, str]:
        """One /chat session: the image, then one question, to its response.done."""
        url = self.base.replace("http://", "ws://") + "/chat"
        async with websockets.connect(url, max_size=None, open_timeout=120) as ws:
            await ws.recv()  # session.created
            await ws.send(frame("session.update", image=self.image, camera=batching.KITTI_CAMERA))
            await ws.send(frame("chat.message", text=f"{batching.QUESTION} ({i})", request_id="1"))
            while True:
                reply = json.loads(await asyncio.wait_for(ws.recv(), 300))
                if reply["type"] == "error":
                    return int(reply["error"]["status"]), json.dumps(reply)
                if reply["type"] == "response.done":
                    ok = reply.get("status") == "completed"
                    return (200 if ok else str(reply.get("status"))), json.dumps(reply)

    async def run(self, n: int, concurrency: int, sample_every: int, first: int = 0) -> None:
        """Requests ``first`` .. ``first + n - 1`` by ``concurrency`` closed-loop clients."""
        next_i, done = first, 0
        limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)

        async def client(http: httpx.AsyncClient) -> None:
            nonlocal next_i, done
            while next_i < first + n:
                i, next_i = next_i, next_i + 1
                try:
                    kind, status, detail = await self.one(http, i)
                except (httpx.HTTPError, OSError, websockets.WebSocketException) as exc:
                    kind, status = SOAK_MIX[i % len(SOAK_MIX)], "transport error"
                    detail = f"{type(exc).__name__}: {exc}"
                self.tally.add(f"soak {kind} #{i}", status, detail)
                self.by_kind[kind][str(status)] += 1
                done += 1
                if sample_every and done % sample_every == 0:
                    self.samples.append((done, rss_bytes(self.pid)))

        async with httpx.AsyncClient(base_url=self.base, timeout=300, limits=limits) as http:
            await asyncio.gather(*(client(http) for _ in range(concurrency)))


def soak(base: str, pid: int, n: int, concurrency: int, warmup: int) -> dict[str, Any]:
    """``warmup`` requests, then ``n``; RSS at start, every n/40 requests, at the end."""
    image = batching.data_url(batching.kitti_jpeg())
    warm = Soak(base, pid, image)
    asyncio.run(warm.run(warmup, concurrency, 0))
    started = time.monotonic()
    measured = Soak(base, pid, image)
    start_rss = rss_bytes(pid)
    asyncio.run(measured.run(n, concurrency, max(1, n // 40), first=warmup))
    seconds = time.monotonic() - started
    end_rss = rss_bytes(pid)
    samples = [(0, start_rss), *measured.samples, (n, end_rss)]

    def mb(value: float) -> float:
        return round(value / 2**20, 1)

    q2 = [rss for done, rss in samples if n / 4 <= done <= n / 2]  # the 2nd quarter
    q2_median = float(np.median(q2)) if q2 else float(start_rss)
    later = [(done, rss) for done, rss in samples if done >= n / 4]
    slope = float(np.polyfit(*zip(*later, strict=True), 1)[0]) if len(later) > 2 else 0.0
    return {
        "requests": n,
        "warmup_requests": warmup,
        "concurrency": concurrency,
        "mix_per_round": dict(collections.Counter(SOAK_MIX)),
        "seconds": round(seconds, 1),
        "requests_per_s": round(n / seconds, 2),
        "rss_mb": {
            "start": mb(start_rss),
            "end": mb(end_rss),
            "max": mb(max(rss for _, rss in samples)),
            "second_quarter_median": mb(q2_median),
            "growth_second_quarter_to_end": mb(end_rss - q2_median),
            "slope_per_1000_requests_after_first_quarter": mb(1000 * slope),
        },
        "rss_samples_mb": [[done, mb(rss)] for done, rss in samples],
        "warmup": warm.tally.summary(),
        **measured.tally.summary(),
        "by_kind": {kind: dict(c) for kind, c in sorted(measured.by_kind.items())},
    }


# ---- signals ---------------------------------------------------------------------------------


def signal_check(model: str, log_dir: Path, signals: tuple[int, ...]) -> dict[str, Any]:
    """Each signal to a fresh ``llmi3d serve``: does it still answer /health/live after?"""
    outcomes: dict[str, Any] = {}
    for number in signals:
        name = signal.Signals(number).name
        # an ignored signal stays ignored in the child (under nohup, SIGHUP): start it default
        inherited = signal.signal(number, signal.SIG_DFL)
        try:
            server = batching.start_ours(model, 8, 5.0, 1, log_dir)
        finally:
            signal.signal(number, inherited)
        try:
            os.kill(server.proc.pid, number)
            time.sleep(2.0)
            exit_code = server.proc.poll()
            try:
                live = httpx.get(server.base + "/health/live", timeout=10).status_code
            except httpx.HTTPError as exc:
                live = type(exc).__name__
            outcomes[name] = {"exit_code": exit_code, "health_live_after": live}
        finally:
            server.stop()
    return outcomes


# ---- concurrent decompression bombs ------------------------------------------------------------

BOMB_SIDE = 6000  # a ~105 KB PNG that decodes to 6000 x 6000 x 3: 108 MB


def bomb_check(model: str, log_dir: Path, n: int) -> dict[str, Any]:
    """``n`` concurrent 6000² PNG bombs against a server whose per-image cap lets one decode
    (``max_image_pixels`` = 36 MP, above the 16.8 MP default that refuses them unread) and
    whose default server-wide budget (``max_pixels_in_flight``) holds one at a time: statuses
    and the server's peak RSS over its RSS before, against the budget in bytes."""
    cap, budget = BOMB_SIDE * BOMB_SIDE, Settings().max_pixels_in_flight
    server = batching.start_ours(
        model, 8, 5.0, 1, log_dir, settings={"LLMI3D_MAX_IMAGE_PIXELS": str(cap)}
    )
    body = ground(image=url_of(crafted_png(BOMB_SIDE, BOMB_SIDE)))
    try:
        before = rss_bytes(server.proc.pid)
        peak, done = before, threading.Event()

        def sample() -> None:
            nonlocal peak
            while not done.is_set():
                peak = max(peak, rss_bytes(server.proc.pid))
                done.wait(0.01)

        sampler = threading.Thread(target=sample)
        sampler.start()

        async def fire() -> list[int]:
            async with httpx.AsyncClient(timeout=120) as http:
                replies = await asyncio.gather(
                    *(http.post(server.base + "/ground", json=body) for _ in range(n))
                )
            return [r.status_code for r in replies]

        try:
            statuses = asyncio.run(fire())
        finally:
            done.set()
            sampler.join()
        after = httpx.post(server.base + "/ground", json=ground(), timeout=60).status_code
    finally:
        server.stop()
    return {
        "bombs": n,
        "image": f"{BOMB_SIDE}x{BOMB_SIDE} PNG, {len(crafted_png(BOMB_SIDE, BOMB_SIDE))} bytes",
        "max_image_pixels": cap,
        "max_pixels_in_flight": budget,
        "budget_mb": round(budget * 3 / 1e6, 1),  # RGB uint8
        "by_status": dict(collections.Counter(str(s) for s in statuses)),
        "rss_before_mb": round(before / 1e6, 1),
        "rss_peak_over_before_mb": round((peak - before) / 1e6, 1),
        "serves_afterwards": after,
    }


# ---- main ------------------------------------------------------------------------------------


def log(message: str) -> None:
    print(f"[audit {time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--model", default="tiny", help="the served model (the audit is of the service)"
    )
    parser.add_argument(
        "--examples",
        type=int,
        default=640,
        help="schema cases per operation and mode (640: 2 564 in all, the audit had 2 529)",
    )
    parser.add_argument(
        "--soak", type=int, default=2000, help="mixed valid requests after the rest (0: none)"
    )
    parser.add_argument("--soak-concurrency", type=int, default=8)
    parser.add_argument("--soak-warmup", type=int, default=100, help="requests before RSS start")
    parser.add_argument(
        "--signals",
        default="SIGHUP,SIGUSR1",
        help="signals each sent to a fresh server, comma-separated ('' : none)",
    )
    parser.add_argument(
        "--bombs", type=int, default=8, help="concurrent 6000² PNG bombs, own server (0: none)"
    )
    parser.add_argument(
        "--hostile",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the hand-made HTTP and WebSocket cases",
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
            per_operation = {}
            if args.examples:
                per_operation = schema_cases(server.base, args.examples, schema)
            if args.hostile:
                hostile_http(server.base, hostile)
                asyncio.run(hostile_ws(server.base, hostile))
                log(f"hostile: {hostile.summary()['cases']} cases")
            still = httpx.post(
                server.base + "/ground", json=ground(), timeout=60
            ).status_code  # the server still serves after it all
            soaked = None
            if args.soak:
                log(f"soak: {args.soak} requests by {args.soak_concurrency} clients")
                soaked = soak(
                    server.base, server.proc.pid, args.soak, args.soak_concurrency, args.soak_warmup
                )
            alive = server.proc.poll() is None
        finally:
            server.stop()
        names = [name.strip() for name in args.signals.split(",") if name.strip()]
        signals = signal_check(
            args.model, Path(logs), tuple(signal.Signals[name] for name in names)
        )
        bombs = bomb_check(args.model, Path(logs), args.bombs) if args.bombs else None
    results = {
        "plan": {
            "model": args.model,
            "examples_per_operation_and_mode": args.examples,
            "soak_requests": args.soak,
            "signals": names,
        },
        "machine": {"cpus": os.cpu_count(), "load_average": list(os.getloadavg())},
        "seconds": round(time.monotonic() - started, 1),
        "schema": {**schema.summary(), "operations": per_operation},
        "hostile": hostile.summary(),
        "serves_afterwards": still,
        "soak": soaked,
        "server_alive_after_soak": alive,
        "signals": signals,
        "bombs": bombs,
    }
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    for family in ("schema", "hostile"):
        summary = results[family]
        log(
            f"{family}: {summary['cases']} cases, {summary['5xx']} x 5xx, "
            f"by status {summary['by_status']}"
        )
    if soaked is not None:
        log(
            f"soak: {soaked['cases']} requests, by status {soaked['by_status']}, "
            f"RSS MB {soaked['rss_mb']}"
        )
    log(f"signals: {signals}")
    log(f"bombs: {bombs}")
    log(f"wrote {args.out}")
    failed = schema.failures or hostile.failures or (soaked is not None and soaked["failures"])
    if bombs is not None:
        failed = failed or any(s.startswith("5") and s != "503" for s in bombs["by_status"])
    return 1 if failed or not alive else 0


if __name__ == "__main__":
    raise SystemExit(main())
