"""WebSocket /chat and the continuous-batching chat engine (DESIGN section 5).

Two layers:

- `ChatEngine` alone, driven step by step with a scripted fake Grounder (exact batch sizes,
  join/leave between steps, cancellation, failure isolation, the token cap);
- the real service: uvicorn on a loopback port, the `tiny` model, the `websockets` client.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import httpx
import numpy as np
import pytest
import websockets
from servicekit import KITTI_K, LiveServer, ManualClock, SlowGrounder, serve, tiny_settings, until
from websockets.exceptions import ConnectionClosed

from model.pipeline.generation import StepEvent
from model.pipeline.grounder import Grounder
from model.pipeline.prediction import Box3DPrediction
from service.chat_engine import ChatEngine, ChatMetrics, GenerationError
from service.protocol import Detection

KITTI_CAMERA = KITTI_K
MAX_NEW = 12  # chat_max_new_tokens of the test servers: answers stay short and fast


# =============================================================================================
# ChatEngine with a scripted fake Grounder
# =============================================================================================

POS = 999
BOX = Box3DPrediction(
    label="box",
    center_2d=(10.0, 20.0),
    depth=5.0,
    center=(0.0, 0.0, 5.0),
    size=(1.0, 1.0, 1.0),
    rotation=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
)


@dataclass(eq=False)
class FakeGeneration:
    answer: str  # emitted one character per step, then a final step gives the box
    emitted: int = 0
    pending: int | None = None  # the engine writes POS here at its token cap
    done: bool = False


class FakeGrounder:
    """`start`/`step` of a Grounder over scripted answers; records every call's batch size."""

    tokenizer = SimpleNamespace(pos_id=POS)

    def __init__(self) -> None:
        self.start_sizes: list[int] = []
        self.step_sizes: list[int] = []

    def start(self, batch: list[str]) -> list[FakeGeneration]:
        self.start_sizes.append(len(batch))
        if "bad" in batch:
            raise ValueError("a bad input")
        return [FakeGeneration(answer) for answer in batch]

    def step(self, live: list[FakeGeneration]) -> list[StepEvent]:
        self.step_sizes.append(len(live))
        if any(g.answer.startswith("!") for g in live):
            raise RuntimeError("model-wide fault")
        events = []
        for g in live:
            assert not g.done, "the engine stepped a finished generation"
            if g.pending == POS or g.emitted == len(g.answer):
                g.done = True
                events.append(StepEvent("", True, g.answer[: g.emitted], BOX))
            else:
                g.emitted += 1
                events.append(StepEvent(g.answer[g.emitted - 1], False, None, None))
        return events


async def _collect(stream: Any) -> list[StepEvent]:
    return [event async for event in stream]


def _drive(engine: ChatEngine, limit: int = 100) -> None:
    for _ in range(limit):
        if not engine.has_work():
            return
        engine.run_step()
    raise AssertionError("the engine did not run out of work")


def test_engine_joins_and_leaves_between_steps() -> None:
    async def main() -> None:
        fake = FakeGrounder()
        engine = ChatEngine(fake, max_batch=8, metrics=ChatMetrics())
        a = engine.submit("abcdef", "a")
        engine.run_step()  # a alone
        b = engine.submit("xy", "b")  # joins at the next step
        _drive(engine)
        events_a, events_b = await _collect(a), await _collect(b)
        # a: 6 chars + box step = 7 steps; b: steps 2..4. b leaves, a goes on alone.
        assert fake.step_sizes == [1, 2, 2, 2, 1, 1, 1]
        assert fake.start_sizes == [1, 1]
        assert "".join(e.text_delta for e in events_a) == "abcdef"
        assert "".join(e.text_delta for e in events_b) == "xy"
        assert events_b[-1].done and events_b[-1].detection == BOX
        assert a.tokens == 7 and b.tokens == 3 and not a.cancelled
        assert engine.active == 0

    asyncio.run(main())


def test_engine_bounds_the_batch_and_prefills_arrivals_together() -> None:
    async def main() -> None:
        fake = FakeGrounder()
        engine = ChatEngine(fake, max_batch=2)
        streams = [engine.submit(answer, f"r{i}") for i, answer in enumerate(["aaaa", "bb", "c"])]
        _drive(engine)
        texts = ["".join(e.text_delta for e in await _collect(s)) for s in streams]
        assert texts == ["aaaa", "bb", "c"]
        assert max(fake.step_sizes) == 2
        assert fake.start_sizes == [2, 1]  # the third waits for a free place, then joins

    asyncio.run(main())


def test_engine_rejects_bad_settings_and_duplicate_ids() -> None:
    with pytest.raises(ValueError, match="max_batch"):
        ChatEngine(FakeGrounder(), max_batch=0)
    with pytest.raises(ValueError, match="max_new_tokens"):
        ChatEngine(FakeGrounder(), max_new_tokens=0)
    no_tokenizer = SimpleNamespace(start=lambda b: [], step=lambda g: [])
    with pytest.raises(ValueError, match="<pos>"):
        ChatEngine(no_tokenizer, max_new_tokens=4)

    async def main() -> None:
        engine = ChatEngine(FakeGrounder())
        engine.submit("abc", "same")
        with pytest.raises(ValueError, match="already running"):
            engine.submit("abc", "same")

    asyncio.run(main())


def test_engine_cancel_drops_a_generation_before_the_next_step() -> None:
    async def main() -> None:
        fake = FakeGrounder()
        engine = ChatEngine(fake)
        long, short = engine.submit("a" * 20, "long"), engine.submit("bbbbb", "short")
        engine.run_step()
        engine.run_step()
        assert engine.cancel("long")
        _drive(engine)
        events = await _collect(long)
        assert long.cancelled and len(events) == 2 and not any(e.done for e in events)
        assert fake.step_sizes[:2] == [2, 2] and set(fake.step_sizes[2:]) == {1}
        assert "".join(e.text_delta for e in await _collect(short)) == "bbbbb"
        assert not engine.cancel("long")  # already gone
        assert not engine.cancel("never-submitted")

    asyncio.run(main())


def test_engine_cancel_before_prefill_never_reaches_the_model() -> None:
    async def main() -> None:
        fake = FakeGrounder()
        engine = ChatEngine(fake)
        stream = engine.submit("abc", "r")
        assert engine.cancel("r")
        assert not engine.has_work()
        assert await _collect(stream) == [] and stream.cancelled
        assert fake.start_sizes == []

    asyncio.run(main())


def test_engine_bad_prefill_fails_only_its_request() -> None:
    async def main() -> None:
        fake = FakeGrounder()
        engine = ChatEngine(fake)
        bad, good = engine.submit("bad", "bad"), engine.submit("fine", "good")
        _drive(engine)
        with pytest.raises(GenerationError):
            await _collect(bad)
        assert "".join(e.text_delta for e in await _collect(good)) == "fine"
        assert fake.start_sizes == [2, 1, 1]  # batched, then one by one

    asyncio.run(main())


def test_engine_failed_step_fails_its_batch_and_the_engine_goes_on() -> None:
    async def main() -> None:
        fake = FakeGrounder()
        engine = ChatEngine(fake)
        broken, mate = engine.submit("!boom", "x"), engine.submit("ok", "y")
        _drive(engine)
        for stream in (broken, mate):
            with pytest.raises(GenerationError):
                await _collect(stream)
        later = engine.submit("later", "z")
        _drive(engine)
        assert "".join(e.text_delta for e in await _collect(later)) == "later"

    asyncio.run(main())


def test_engine_token_cap_feeds_pos_so_the_answer_keeps_its_box() -> None:
    async def main() -> None:
        engine = ChatEngine(FakeGrounder(), max_new_tokens=3)
        capped, short = engine.submit("abcdefgh", "c"), engine.submit("ab", "s")
        _drive(engine)
        events = await _collect(capped)
        assert [e.text_delta for e in events] == ["a", "b", "c", ""]
        assert events[-1].done and events[-1].detection == BOX and events[-1].answer == "abc"
        assert [e.text_delta for e in await _collect(short)] == ["a", "b", ""]  # under the cap

    asyncio.run(main())


# =============================================================================================
# The real service on loopback
# =============================================================================================


@dataclass
class ChatServer:
    """``servicekit.serve``'s live server with the spy around its grounder."""

    live: LiveServer
    grounder: SlowGrounder  # records what prepare saw

    @property
    def url(self) -> str:  # ws://127.0.0.1:port/chat
        return self.live.ws_url

    @property
    def app(self) -> Any:
        return self.live.app


@contextlib.contextmanager
def serve_chat(
    grounder: Grounder,
    step_delay_s: float = 0.0,
    clock: ManualClock | None = None,
    uvicorn_overrides: dict[str, Any] | None = None,
    **overrides: Any,
) -> Iterator[ChatServer]:
    spy = SlowGrounder(grounder, step_delay=step_delay_s)
    settings = tiny_settings(**{"chat_max_new_tokens": MAX_NEW, **overrides})
    with serve(settings, grounder=spy, clock=clock, **(uvicorn_overrides or {})) as live:
        yield ChatServer(live, spy)


@pytest.fixture(scope="module")
def chat_server(tiny_grounder: Grounder) -> Iterator[ChatServer]:
    # A small step delay makes the sessions' generations overlap in time on any machine.
    with serve_chat(tiny_grounder, step_delay_s=0.002) as running:
        yield running


async def _connect(url: str, **kwargs: Any) -> Any:
    ws = await websockets.connect(url, max_size=None, **kwargs)
    created = json.loads(await ws.recv())
    assert created["type"] == "session.created"
    return ws


async def _send(ws: Any, frame: dict[str, Any]) -> None:
    await ws.send(json.dumps(frame))


async def _until_done(ws: Any, request_id: str | None = None) -> list[dict[str, Any]]:
    """Frames up to and including the `response.done` (or `error`) of `request_id`."""
    frames = []
    while True:
        frame = json.loads(await asyncio.wait_for(ws.recv(), 30))
        frames.append(frame)
        if frame["type"] in ("response.done", "error") and (
            request_id is None or frame.get("request_id") == request_id
        ):
            return frames


async def _session(url: str, kitti_url: str, **headers: str) -> Any:
    ws = await _connect(url, additional_headers=headers or None)
    await _send(ws, {"type": "session.update", "image": kitti_url, "camera": KITTI_CAMERA})
    updated = json.loads(await ws.recv())
    assert updated["type"] == "session.updated", updated
    assert updated["image"] == {"width": 1242, "height": 375}
    return ws


async def _ask(ws: Any, text: str, request_id: str, **extra: Any) -> list[dict[str, Any]]:
    await _send(ws, {"type": "chat.message", "text": text, "request_id": request_id, **extra})
    return await _until_done(ws, request_id)


def _of_type(frames: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [f for f in frames if f["type"] == kind]


def _metric(text: str, name: str) -> float:
    match = re.search(rf"^{re.escape(name)} (\S+)$", text, re.MULTILINE)
    assert match, f"{name} not in /metrics"
    return float(match.group(1))


def test_session_created_describes_the_model_and_limits(chat_server: ChatServer) -> None:
    async def main() -> None:
        async with websockets.connect(chat_server.url) as ws:
            created = json.loads(await ws.recv())
        assert created["type"] == "session.created"
        assert created["session"]["model"] == "llmi3d-tiny"
        assert re.fullmatch(r"[0-9a-f]{32}", created["session"]["id"])
        assert created["session"]["limits"]["max_new_tokens"] == MAX_NEW

    asyncio.run(main())


def test_streamed_deltas_concatenate_to_the_answer_and_end_with_a_detection(
    chat_server: ChatServer, kitti_url: str
) -> None:
    async def main() -> list[dict[str, Any]]:
        ws = await _session(chat_server.url, kitti_url)
        async with ws:
            return await _ask(ws, "which car is nearest?", "q1", include=["corners_2d"])

    frames = asyncio.run(main())
    deltas = _of_type(frames, "response.text.delta")
    (done,) = _of_type(frames, "response.done")
    assert done["status"] == "completed"
    assert len(deltas) >= 1 and "".join(d["delta"] for d in deltas) == done["answer"]
    assert done["usage"]["tokens"] >= len(deltas)
    # The tiny model never chooses <pos> itself: the cap feeds it, so every answer has its box.
    assert done["usage"]["tokens"] == MAX_NEW + 1
    assert done["usage"]["ttft_ms"] > 0
    (frame,) = _of_type(frames, "response.detection")
    assert [f["type"] for f in frames][-2:] == ["response.detection", "response.done"]
    detection = Detection.model_validate(frame["detection"])  # the /ground object
    assert detection.label == (done["answer"].strip() or "which car is nearest?")
    assert detection.depth > 0 and math.isclose(detection.box_3d.center[2], detection.depth)
    assert math.isclose(sum(q * q for q in detection.box_3d.rotation.quaternion_wxyz), 1.0)
    assert detection.corners_2d is not None and len(detection.corners_2d) == 8
    x1, y1, x2, y2 = detection.bbox_2d or (0, 0, 0, 0)
    assert 0 <= x1 < x2 <= 1242 and 0 <= y1 < y2 <= 375
    # The box is decoded with the session's camera: its centre projects to center_2d.
    X, Y, Z = detection.box_3d.center
    u = KITTI_CAMERA["fx"] * X / Z + KITTI_CAMERA["cx"]
    v = KITTI_CAMERA["fy"] * Y / Z + KITTI_CAMERA["cy"]
    assert np.allclose((u, v), detection.center_2d, atol=1e-3)


def test_chat_message_without_an_image_is_an_error_frame(chat_server: ChatServer) -> None:
    async def main() -> list[dict[str, Any]]:
        async with await _connect(chat_server.url) as ws:
            return await _ask(ws, "what is this?", "q0")

    (error,) = asyncio.run(main())
    assert error["type"] == "error" and error["request_id"] == "q0"
    assert error["error"]["status"] == 400 and "session.update" in error["error"]["detail"]


def test_history_of_earlier_turns_reaches_the_prompt(
    chat_server: ChatServer, kitti_url: str
) -> None:
    async def main() -> str:
        async with await _session(chat_server.url, kitti_url) as ws:
            first = _of_type(await _ask(ws, "first question", "h1"), "response.done")[0]
            second = _of_type(await _ask(ws, "second question", "h2"), "response.done")[0]
            # A new image starts a new conversation: no history for the next question.
            await _send(ws, {"type": "session.update", "image": kitti_url})
            await _until_done_type(ws, "session.updated")
            await _ask(ws, "third question", "h3")
        assert second["status"] == "completed"
        return first["answer"]

    first = asyncio.run(main())
    seen = {item.text: item for item in chat_server.grounder.prepared if item.task == "vqa"}
    assert seen["first question"].history == ()
    assert seen["second question"].history == (("first question", first),)
    assert seen["third question"].history == ()
    # The history changes what the model is fed: the second prompt's tokens hold the first turn.
    prompt_one = chat_server.grounder.prepare(seen["first question"]).token_ids
    prompt_two = chat_server.grounder.prepare(seen["second question"]).token_ids
    turn = f"USER: first question\nASSISTANT: {first}\n".encode()
    assert len(prompt_two) == len(prompt_one) + len(turn) + 1  # "second" is 1 byte longer
    assert bytes(int(t) for t in prompt_two if t < 256).find(turn) >= 0


async def _until_done_type(ws: Any, kind: str) -> dict[str, Any]:
    while True:
        frame = json.loads(await asyncio.wait_for(ws.recv(), 30))
        if frame["type"] == kind:
            return frame


def test_history_is_trimmed_oldest_first_to_fit_the_context(
    tiny_grounder: Grounder, kitti_url: str
) -> None:
    with serve_chat(tiny_grounder, max_prompt_chars=2000) as srv:
        budget = tiny_grounder.config.prompt_budget
        long_question = "x" * 900  # two such turns plus a third question overflow the budget

        async def main() -> None:
            async with await _session(srv.url, kitti_url) as ws:
                for i in range(3):
                    frames = await _ask(ws, f"{i}" + long_question, f"t{i}")
                    assert _of_type(frames, "response.done"), frames

        asyncio.run(main())
    asked = [item for item in srv.grounder.prepared if item.task == "vqa"]
    assert [item.text[0] for item in asked] == ["0", "1", "2"]
    assert [q[0] for q, _ in asked[2].history] == ["1"]  # turn 0 dropped, turn 1 kept
    assert asked[1].history == ((asked[0].text, asked[1].history[0][1]),)
    # Trimming was needed: with both earlier turns the prompt does not fit the context.
    full = dataclasses.replace(asked[2], history=(*asked[1].history, *asked[2].history))
    with pytest.raises(ValueError, match="context"):
        tiny_grounder.prepare(full)
    assert sum(len(q) + len(a) for q, a in full.history) + len(asked[2].text) > budget - 900


def test_cancel_stops_a_generation_mid_stream(tiny_grounder: Grounder, kitti_url: str) -> None:
    # A slow step (20 ms) and a large budget: the cancel lands long before the answer ends.
    with serve_chat(tiny_grounder, step_delay_s=0.02, chat_max_new_tokens=100) as srv:

        async def main() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
            async with await _session(srv.url, kitti_url) as ws:
                await _send(ws, {"type": "chat.message", "text": "talk", "request_id": "c1"})
                first = await _until_done_type(ws, "response.text.delta")
                await _send(ws, {"type": "request.cancel", "request_id": "c1"})
                frames = [first, *await _until_done(ws, "c1")]
                # the session goes on: a new question is answered in full
                after = await _ask(ws, "and now?", "c2")
            return frames, after

        frames, after = asyncio.run(main())
    (done,) = _of_type(frames, "response.done")
    assert done["status"] == "cancelled"
    assert 1 <= done["usage"]["tokens"] < 50
    assert not _of_type(frames, "response.detection")
    assert done["answer"] == "".join(f["delta"] for f in _of_type(frames, "response.text.delta"))
    assert _of_type(after, "response.done")[0]["status"] == "completed"


def test_cancel_of_an_unknown_request_is_an_error_frame(chat_server: ChatServer) -> None:
    async def main() -> list[dict[str, Any]]:
        async with await _connect(chat_server.url) as ws:
            await _send(ws, {"type": "request.cancel", "request_id": "nope"})
            return await _until_done(ws)

    (error,) = asyncio.run(main())
    assert error["error"]["status"] == 404 and error["request_id"] == "nope"


def _chat(request_id: str, text: str = "q", **fields: Any) -> str:
    return json.dumps({"type": "chat.message", "request_id": request_id, "text": text, **fields})


def test_bad_frames_get_error_frames_and_the_session_goes_on(
    chat_server: ChatServer, kitti_url: str
) -> None:
    bad = [
        ("{not json", 400, None),
        ("[1, 2]", 400, None),
        (json.dumps({"type": "chat.shout", "request_id": "u"}), 400, "u"),
        (json.dumps({"type": "chat.message", "request_id": "e", "text": ""}), 422, "e"),
        (_chat("b1", box_2d=[9, 9, 1, 1]), 422, "b1"),
        (_chat("b2", box_2d=[0, 0, 5000, 10]), 422, "b2"),  # outside the 1242x375 image
        (_chat("b3", surprise=1), 422, "b3"),
        (_chat("b4", include=["everything"]), 422, "b4"),
        (json.dumps({"type": "ping", "request_id": "bad id with spaces"}), 422, None),
        (json.dumps({"type": "session.update", "image": "data:image/png;base64,AAAA"}), 400, None),
        (
            json.dumps({"type": "session.update", "camera": {"fx": -1, "fy": 1, "cx": 0, "cy": 0}}),
            422,
            None,
        ),
        (_chat("b5", text="x" * 5000), 413, "b5"),
        ("[" * 100_000 + "]" * 100_000, 400, None),
    ]

    async def main() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        async with await _session(chat_server.url, kitti_url) as ws:
            errors = []
            for text, _, _ in bad:
                await ws.send(text)
                errors.append(json.loads(await asyncio.wait_for(ws.recv(), 10)))
            await ws.send(b"\x00binary")
            errors.append(json.loads(await asyncio.wait_for(ws.recv(), 10)))
            return errors, await _ask(ws, "still there?", "ok")

    errors, frames = asyncio.run(main())
    for (text, status, request_id), error in zip(bad, errors[:-1], strict=True):
        assert error["type"] == "error", text[:80]
        assert error["error"]["status"] == status, (text[:80], error)
        assert error["request_id"] == request_id
        assert set(error["error"]) >= {"type", "title", "status", "detail", "request_id"}
    assert errors[-1]["type"] == "error" and "binary" in errors[-1]["error"]["detail"]
    assert _of_type(frames, "response.done")[0]["status"] == "completed"


def test_a_second_message_while_streaming_is_refused(
    chat_server: ChatServer, kitti_url: str
) -> None:
    async def main() -> list[dict[str, Any]]:
        async with await _session(chat_server.url, kitti_url) as ws:
            await _send(ws, {"type": "chat.message", "text": "one", "request_id": "m1"})
            await _send(ws, {"type": "chat.message", "text": "two", "request_id": "m2"})
            frames = await _until_done(ws, "m2")
            frames += await _until_done(ws, "m1")
            return frames

    frames = asyncio.run(main())
    (error,) = _of_type(frames, "error")
    assert error["request_id"] == "m2" and error["error"]["status"] == 409
    assert _of_type(frames, "response.done")[0]["status"] == "completed"


def test_concurrent_sessions_match_solo_answers_and_batch_their_steps(
    chat_server: ChatServer, kitti_url: str
) -> None:
    n = 8
    questions = [f"question number {i}?" for i in range(n)]
    boxes = [None, (300.0, 150.0, 420.0, 220.0)] * (n // 2)

    async def one(i: int, go: asyncio.Event | None = None) -> dict[str, Any]:
        extra = {"box_2d": boxes[i]} if boxes[i] else {}
        async with await _session(chat_server.url, kitti_url) as ws:
            if go is not None:
                ready.append(i)
                await go.wait()  # every session has its image: ask all at once
            frames = await _ask(ws, questions[i], f"s{i}", **extra)
        (done,) = _of_type(frames, "response.done")
        (detection,) = _of_type(frames, "response.detection")
        return {"done": done, "detection": detection["detection"]}

    ready: list[int] = []

    async def together() -> list[dict[str, Any]]:
        go = asyncio.Event()
        tasks = [asyncio.create_task(one(i, go)) for i in range(n)]
        while len(ready) < n:
            await asyncio.sleep(0.01)
        go.set()
        return await asyncio.gather(*tasks)

    solo = [asyncio.run(one(i)) for i in range(n)]
    before = httpx.get(chat_server.live.url + "/metrics").text
    concurrent = asyncio.run(together())
    after = httpx.get(chat_server.live.url + "/metrics").text
    for alone, batched in zip(solo, concurrent, strict=True):
        assert batched["done"]["answer"] == alone["done"]["answer"]
        a, b = alone["detection"], batched["detection"]
        assert np.allclose(a["box_3d"]["center"], b["box_3d"]["center"], atol=1e-3)
        assert np.allclose(a["center_2d"], b["center_2d"], atol=1e-2)
    assert len({s["detection"]["center_2d"][0] for s in solo}) > 1  # the prompts do differ

    def delta(name: str) -> float:
        return _metric(after, name) - _metric(before, name)

    family = "llmi3d_chat_step_batch_size"
    steps, singles = delta(f"{family}_count"), delta(f'{family}_bucket{{le="1.0"}}')
    mean = delta(f"{family}_sum") / steps
    assert singles < steps and mean > 2, (steps, singles, mean)
    tokens = sum(c["done"]["usage"]["tokens"] for c in concurrent)
    assert delta("llmi3d_chat_tokens_total") == tokens


def test_ground_request_answers_with_a_detection_and_done(
    chat_server: ChatServer, kitti_url: str
) -> None:
    async def main() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        async with await _connect(chat_server.url) as ws:
            body = {"image": kitti_url, "camera": KITTI_CAMERA, "prompt": {"text": "the car"}}
            await _send(ws, {"type": "ground.request", "request_id": "g1", **body})
            with_image = await _until_done(ws, "g1")
            # without an image and no session image: an error frame
            await _send(ws, {"type": "ground.request", "request_id": "g2", "prompt": {"text": "x"}})
            without = await _until_done(ws, "g2")
        return with_image, without

    frames, without = asyncio.run(main())
    (detection,) = _of_type(frames, "response.detection")
    (done,) = _of_type(frames, "response.done")
    assert done["status"] == "completed" and done["batch_size"] >= 1 and done["answer"] is None
    assert Detection.model_validate(detection["detection"]).label == "the car"
    (error,) = without
    assert error["type"] == "error" and error["error"]["status"] == 400


def test_ping_pong(chat_server: ChatServer) -> None:
    async def main() -> dict[str, Any]:
        async with await _connect(chat_server.url) as ws:
            await _send(ws, {"type": "ping", "request_id": "p1"})
            return json.loads(await ws.recv())

    assert asyncio.run(main()) == {"type": "pong", "request_id": "p1"}


async def _close_code(url: str, frames: list[str | bytes] = (), **kwargs: Any) -> tuple[int, str]:
    async with websockets.connect(url, max_size=None, **kwargs) as ws:
        for frame in frames:
            await ws.send(frame)
        with contextlib.suppress(ConnectionClosed):
            while True:
                await asyncio.wait_for(ws.recv(), 10)
    assert ws.close_code is not None
    return ws.close_code, ws.close_reason or ""


def test_auth_missing_or_wrong_key_closes_1008(tiny_grounder: Grounder) -> None:
    with serve_chat(tiny_grounder, api_keys=["s3cret"]) as srv:
        assert asyncio.run(_close_code(srv.url))[0] == 1008
        assert asyncio.run(_close_code(srv.url + "?api_key=wrong"))[0] == 1008
        bad_header = {"Authorization": "Bearer wrong"}
        assert asyncio.run(_close_code(srv.url, additional_headers=bad_header))[0] == 1008

        async def pong(url: str, **kwargs: Any) -> str:
            async with await _connect(url, **kwargs) as ws:
                await _send(ws, {"type": "ping"})
                return json.loads(await ws.recv())["type"]

        assert asyncio.run(pong(srv.url, additional_headers={"X-API-Key": "s3cret"})) == "pong"
        bearer = {"Authorization": "Bearer s3cret"}
        assert asyncio.run(pong(srv.url, additional_headers=bearer)) == "pong"
        assert asyncio.run(pong(srv.url + "?api_key=s3cret")) == "pong"


def test_oversize_frame_closes_1009(tiny_grounder: Grounder) -> None:
    # uvicorn enforces the limit (ws_max_size = ws_max_message_bytes) and closes 1009 itself.
    with serve_chat(tiny_grounder, ws_max_message_bytes=4096) as srv:
        small = json.dumps({"type": "ping", "pad": "x" * 3000})  # under: an error frame
        code, _ = asyncio.run(_close_code(srv.url, [small, "x" * 5000]))
    assert code == 1009


def test_oversize_frame_closes_1009_behind_a_laxer_transport(tiny_grounder: Grounder) -> None:
    # The route checks the limit too, for servers started with a larger ws_max_size.
    laxer = {"ws_max_size": 1 << 20}
    with serve_chat(tiny_grounder, ws_max_message_bytes=4096, uvicorn_overrides=laxer) as srv:
        small = json.dumps({"type": "ping", "pad": "x" * 3000})
        code, reason = asyncio.run(_close_code(srv.url, [small, "x" * 5000]))
    assert code == 1009 and "5000 bytes is over the limit of 4096" in reason


def test_pings_do_not_hold_an_idle_session_or_its_image(
    tiny_grounder: Grounder, kitti_url: str
) -> None:
    """On a clock the test moves: requests reset the idle timer, pings do not; the idle close
    is 1000 with a reason and gives the session's image back to the pixel budget."""
    clock = ManualClock()
    with serve_chat(tiny_grounder, clock=clock, chat_idle_timeout_s=100) as srv:

        async def ping(ws: Any) -> None:
            await _send(ws, {"type": "ping"})
            assert json.loads(await ws.recv())["type"] == "pong"

        async def main() -> tuple[int | None, str | None, float]:
            ws = await _session(srv.url, kitti_url)  # session.update: work, at t = 0
            held = srv.live.metric("llmi3d_decoded_pixels")
            clock.advance(60)
            await _send(ws, {"type": "session.update", "camera": KITTI_CAMERA})  # work, t = 60
            assert json.loads(await ws.recv())["type"] == "session.updated"
            clock.advance(60)  # t = 120: 60 s since the last request, open
            await ping(ws)
            clock.advance(30)  # t = 150: 90 s since the last request, the pings do not count
            await ping(ws)
            clock.advance(20)  # t = 170: 110 s since the last request -> closed
            with contextlib.suppress(ConnectionClosed):
                await asyncio.wait_for(ws.recv(), 30)
            return ws.close_code, ws.close_reason, held

        code, reason, held = asyncio.run(main())
        until(lambda: srv.live.metric("llmi3d_decoded_pixels") == 0, "image released")
    assert held == 1242 * 375  # the session held its image in the budget
    assert code == 1000 and reason == "idle timeout: no request for 100 s"


def test_too_many_sessions_close_1013(tiny_grounder: Grounder) -> None:
    with serve_chat(tiny_grounder, chat_max_sessions=1) as srv:

        async def main() -> tuple[int, str]:
            async with await _connect(srv.url):
                return await _close_code(srv.url)

        code, reason = asyncio.run(main())
        assert code == 1013 and "too many" in reason

        async def pong_after_the_first_left() -> str:
            async with await _connect(srv.url) as ws:
                await _send(ws, {"type": "ping"})
                return json.loads(await ws.recv())["type"]

        assert asyncio.run(pong_after_the_first_left()) == "pong"


def test_shutdown_hook_closes_sessions_1001(tiny_grounder: Grounder, kitti_url: str) -> None:
    with serve_chat(tiny_grounder, step_delay_s=0.02, chat_max_new_tokens=100) as srv:

        async def main() -> tuple[list[dict[str, Any]], int | None, int]:
            ws = await _session(srv.url, kitti_url)
            await _send(ws, {"type": "chat.message", "text": "long answer", "request_id": "z"})
            await _until_done_type(ws, "response.text.delta")
            await asyncio.get_running_loop().run_in_executor(
                None, srv.live.call, srv.app.state.chat.close_all()
            )
            frames = []
            with contextlib.suppress(ConnectionClosed):
                while True:
                    frames.append(json.loads(await asyncio.wait_for(ws.recv(), 10)))
            late = await _close_code(srv.url)
            return frames, ws.close_code, late[0]

        frames, code, late = asyncio.run(main())
    assert frames[-1]["type"] == "response.done" and frames[-1]["status"] == "cancelled"
    assert code == 1001
    assert late == 1001  # no new sessions once shutting down
    assert srv.app.state.chat.engine.active == 0  # the running generation was cancelled


def test_not_ready_closes_1013_and_ready_again_serves(chat_server: ChatServer) -> None:
    async def pong() -> str:
        async with await _connect(chat_server.url) as ws:
            await _send(ws, {"type": "ping"})
            return json.loads(await ws.recv())["type"]

    chat_server.app.state.ready = False  # what the lifespan sets while loading
    try:
        code, reason = asyncio.run(_close_code(chat_server.url))
    finally:
        chat_server.app.state.ready = True
    assert code == 1013 and "not ready" in reason
    assert asyncio.run(pong()) == "pong"


def test_a_ground_request_uses_the_cameras_ground_plane(
    chat_server: ChatServer, kitti_url: str
) -> None:
    async def ask(camera: dict[str, Any], request_id: str) -> dict[str, Any]:
        async with await _connect(chat_server.url) as ws:
            body = {"image": kitti_url, "camera": camera, "prompt": {"text": "the car"}}
            await _send(ws, {"type": "ground.request", "request_id": request_id, **body})
            (detection,) = _of_type(await _until_done(ws, request_id), "response.detection")
            return detection["detection"]

    plain = asyncio.run(ask(KITTI_CAMERA, "a"))
    on_plane = asyncio.run(ask({**KITTI_CAMERA, "ground_plane": [0, -1, 0, 1.65]}, "b"))
    assert on_plane["depth"] != pytest.approx(plain["depth"], rel=1e-3)
    assert on_plane["center_2d"] == pytest.approx(plain["center_2d"], abs=1e-3)  # same ray
