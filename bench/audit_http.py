"""The audit's hostile HTTP cases (``bench/audit.py``), in the style of
``tests/service/test_audit.py`` and ``test_hostile.py``: degenerate cameras and prompts, bad
charsets, crafted and truncated images, bad multipart, SSRF URLs, OpenAI conversations and their
extension fields, header and method abuse, and heads and bodies that break HTTP/1.1 (sent on a
raw socket)."""

from __future__ import annotations

import contextlib
import json
import socket
import zlib
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import urlparse

import httpx
from audit_images import SMALL, crafted_png, ground, jpeg, png, url_of
from audit_record import Tally

# ---- hostile cases: HTTP -------------------------------------------------------------------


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
