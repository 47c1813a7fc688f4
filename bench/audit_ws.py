"""The audit's hostile WebSocket cases (``bench/audit.py``): bad JSON, binary and oversized
frames, bad cameras and images in ``session.update``, requests before an image, request ids,
ping floods, and two sessions numbering their requests from "1"."""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Iterator
from typing import Any

import websockets
from audit_images import SMALL, crafted_png, png, url_of
from audit_record import Tally

# ---- hostile cases: WebSocket --------------------------------------------------------------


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
