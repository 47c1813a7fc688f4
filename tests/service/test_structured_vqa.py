"""Structured VQA (model/pipeline/scene_qa.py) behind every transport: the shipped default's
answers are written from the 3D boxes and are the same over /ground task "vqa", WebSocket /chat
and /v1/chat/completions, follow-ups included."""

from __future__ import annotations

import asyncio
import json
import math
import re
from collections.abc import Iterator
from typing import Any

import pytest
import websockets
from servicekit import KITTI_K, LiveServer, serve, tiny_settings

from model.pipeline.answers import UNANSWERABLE

pytestmark = pytest.mark.slow

QUESTION = "How far away is the nearest car?"
FOLLOW_UP = "And how tall is it?"


@pytest.fixture(scope="module")
def server() -> Iterator[LiveServer]:
    settings = tiny_settings(model="default", preprocess_processes=0, max_wait_ms=5)
    with serve(settings) as live:
        assert live.app.state.grounding.structured_vqa
        yield live


def ground_vqa(server: LiveServer, image: str, text: str) -> dict[str, Any]:
    body = {"image": image, "camera": KITTI_K, "prompt": {"text": text}, "task": "vqa"}
    with server.client() as client:
        r = client.post("/ground", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def openai_chat(
    server: LiveServer, image: str, turns: list[tuple[str, str | None]], stream: bool = False
) -> tuple[str, dict[str, Any]]:
    messages: list[dict[str, Any]] = []
    for i, (question, answer) in enumerate(turns):
        content: list[dict[str, Any]] = [{"type": "text", "text": question}]
        if i == 0:
            content.insert(0, {"type": "image_url", "image_url": {"url": image}})
        messages.append({"role": "user", "content": content})
        if answer is not None:
            messages.append({"role": "assistant", "content": answer})
    body = {"model": "x", "messages": messages, "stream": stream, "llmi3d": {"camera": KITTI_K}}
    with server.client() as client:
        r = client.post("/v1/chat/completions", json=body)
    assert r.status_code == 200, r.text
    if not stream:
        completion = r.json()
        return completion["llmi3d"]["answer"], completion["llmi3d"]
    chunks = [json.loads(line[6:]) for line in r.text.splitlines() if line.startswith("data: {")]
    text = "".join(c["choices"][0]["delta"].get("content", "") for c in chunks)
    return text, chunks[-1]["llmi3d"]


async def ws_chat(server: LiveServer, image: str, questions: list[str]) -> list[dict[str, Any]]:
    """Each question's answer, detections and done frame over one /chat session."""
    out = []
    async with websockets.connect(server.ws_url, max_size=None) as ws:
        await ws.recv()  # session.created
        update = {"type": "session.update", "image": image, "camera": KITTI_K}
        await ws.send(json.dumps(update))
        assert json.loads(await ws.recv())["type"] == "session.updated"
        for i, text in enumerate(questions):
            await ws.send(json.dumps({"type": "chat.message", "request_id": str(i), "text": text}))
            deltas, detections = [], []
            while True:
                frame = json.loads(await asyncio.wait_for(ws.recv(), 60))
                assert frame["type"] != "error", frame
                if frame["type"] == "response.text.delta":
                    deltas.append(frame["delta"])
                elif frame["type"] == "response.detection":
                    detections.append(frame["detection"])
                elif frame["type"] == "response.done":
                    out.append({"text": "".join(deltas), "done": frame, "detections": detections})
                    break
    return out


def test_the_same_question_gets_the_same_answer_over_every_transport(
    server: LiveServer, kitti_url: str
) -> None:
    ground = ground_vqa(server, kitti_url, QUESTION)
    answer = ground["answer"]
    assert re.fullmatch(r"The nearest car is about \d+\.\d m away\.", answer), answer
    assert ground["detections"], ground
    openai_text, openai_ext = openai_chat(server, kitti_url, [(QUESTION, None)])
    streamed_text, streamed_ext = openai_chat(server, kitti_url, [(QUESTION, None)], stream=True)
    (ws,) = server.call(ws_chat(server, kitti_url, [QUESTION]), timeout=120)
    assert openai_text == streamed_ext["answer"] == ws["text"] == ws["done"]["answer"] == answer
    assert streamed_text.startswith(answer)  # then the boxes as JSON
    centre = ground["detections"][0]["box_3d"]["center"]
    for detections in (openai_ext["detections"], streamed_ext["detections"], ws["detections"]):
        assert detections[0]["box_3d"]["center"] == pytest.approx(centre)


def test_a_question_about_an_object_uses_the_box_its_caption_grounds(
    server: LiveServer, kitti_url: str
) -> None:
    """One reading of a candidate: the question's nearest car is the caption's, read as the
    detector's box on the ground the frame's detections give (`depth_sources`), at the same
    3D centre; the answer's distance is that box's."""
    caption = {"image": kitti_url, "camera": KITTI_K, "prompt": {"text": "the nearest car"}}
    with server.client() as client:
        r = client.post("/ground", json=caption)
    assert r.status_code == 200, r.text
    grounded = r.json()["detections"][0]["box_3d"]
    answered = ground_vqa(server, kitti_url, QUESTION)
    box = answered["detections"][0]["box_3d"]
    assert box["center"] == pytest.approx(grounded["center"], rel=1e-4, abs=1e-4)
    assert box["size"] == pytest.approx(grounded["size"], rel=1e-4, abs=1e-4)
    sources = answered["detections"][0]["depth_sources"]
    assert {"detector", "ground_plane_estimated"} <= set(sources)
    metres = float(re.search(r"(\d+\.\d) m", answered["answer"]).group(1))  # type: ignore[union-attr]
    assert metres == pytest.approx(math.dist((0.0, 0.0, 0.0), box["center"]), abs=0.051)


def test_a_follow_up_refers_to_the_earlier_turns_object_over_ws_and_openai(
    server: LiveServer, kitti_url: str
) -> None:
    first, second = server.call(ws_chat(server, kitti_url, [QUESTION, FOLLOW_UP]), timeout=120)
    assert re.fullmatch(r"The car is about \d\.\d m tall\.", second["text"]), second["text"]
    # "it" is the nearest car: the box the first answer used
    assert second["detections"][0]["box_3d"] == first["detections"][0]["box_3d"]
    text, ext = openai_chat(server, kitti_url, [(QUESTION, first["text"]), (FOLLOW_UP, None)])
    assert text == second["text"]
    assert ext["detections"][0]["box_3d"]["center"] == pytest.approx(
        first["detections"][0]["box_3d"]["center"]
    )


def test_what_cannot_be_answered_says_so_with_no_box(server: LiveServer, kitti_url: str) -> None:
    bus = ground_vqa(server, kitti_url, "How tall is the bus?")
    assert bus["answer"] == "I could not find a bus in the image." and bus["detections"] == []
    odd = ground_vqa(server, kitti_url, "What colour is the sky?")
    assert odd["answer"] == UNANSWERABLE and odd["detections"] == []
    pronoun = ground_vqa(server, kitti_url, "How tall is it?")
    assert pronoun["answer"].startswith("I do not know which object you mean")


def test_a_chat_message_before_an_image_is_an_error_frame(server: LiveServer) -> None:
    async def go() -> dict[str, Any]:
        async with websockets.connect(server.ws_url, max_size=None) as ws:
            await ws.recv()
            await ws.send(json.dumps({"type": "chat.message", "request_id": "1", "text": "hi"}))
            return json.loads(await ws.recv())

    frame = server.call(go())
    assert frame["type"] == "error" and frame["error"]["status"] == 400, frame


def test_the_tiny_model_still_generates() -> None:
    with serve(tiny_settings()) as live:
        assert not live.app.state.grounding.structured_vqa


def test_the_cli_chat_gets_the_same_answers(
    server: LiveServer, kitti_url: str, kitti_png: bytes, tmp_path, capsys, monkeypatch
) -> None:
    """`llmi3d chat` (clients/commands.py, the SDK over /chat) asks both turns; its answers
    are the ones /ground and /v1/chat/completions give."""
    import io

    from clients.cli import main

    image = tmp_path / "kitti.png"
    image.write_bytes(kitti_png)
    first = ground_vqa(server, kitti_url, QUESTION)["answer"]
    second, _ = openai_chat(server, kitti_url, [(QUESTION, first), (FOLLOW_UP, None)])
    monkeypatch.setattr("sys.stdin", io.StringIO(f"{QUESTION}\n{FOLLOW_UP}\n/quit\n"))
    camera = [f"--{k}={v}" for k, v in KITTI_K.items()]
    assert main(["chat", str(image), *camera, "--url", server.url]) == 0
    out = capsys.readouterr().out
    assert f"llmi3d: {first}" in out and f"llmi3d: {second}" in out, out
