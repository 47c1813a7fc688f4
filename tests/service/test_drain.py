"""Graceful shutdown (DESIGN section 6): SIGTERM -> accepted requests finish -> exit 0.

The servers here are real processes: ``slow_server.py`` (``run_uvicorn`` with a gated tiny
model: requests stay queued and running until the test has sent SIGTERM and opens the gate;
one process or several workers) and ``llmi3d serve``. No step waits for a time window.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets
from servicekit import REPO, data_url, free_port, until, wait_ready

HERE = Path(__file__).resolve().parent


def start(args: list[str], port: int) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env = {k: v for k, v in env.items() if not k.startswith("LLMI3D_") or k == "LLMI3D_SHARED_DATA"}
    proc = subprocess.Popen(
        args, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    end = time.monotonic() + 90
    while time.monotonic() < end and proc.poll() is None:
        try:
            wait_ready(f"http://127.0.0.1:{port}", timeout=1)
            return proc
        except TimeoutError:
            continue
    proc.kill()
    raise AssertionError(proc.communicate()[0][-3000:])


def post_all(
    url: str, image: str, n: int, first: int = 0
) -> tuple[list[threading.Thread], list[object]]:
    """``n`` requests with texts ``r<first>`` ... in threads; results in order."""
    results: list[object] = [None] * n

    def one(i: int) -> None:
        text = f"r{first + i}"
        try:
            with httpx.Client(timeout=60) as client:
                r = client.post(f"{url}/ground", json={"image": image, "prompt": {"text": text}})
                results[i] = (r.status_code, r.json().get("detections", [{}])[0].get("label"))
        except Exception as exc:  # recorded, asserted below
            results[i] = exc

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    return threads, results


def prepared(trace: Path) -> dict[str, int]:
    """``{prompt text: worker pid}`` of the requests the server's model has prepared."""
    names = [name.split("-", 1) for name in os.listdir(trace) if not name.startswith("ready-")]
    return {text: int(pid) for pid, text in names}


def ready_workers(trace: Path) -> int:
    return sum(1 for name in os.listdir(trace) if name.startswith("ready-"))


def until_not_ready(url: str) -> int | None:
    """Poll readiness until it is off: 503, or None once the listener is closed."""
    while True:
        try:
            status = httpx.get(f"{url}/health/ready", timeout=10).status_code
        except httpx.TransportError:
            return None
        if status != 200:
            return status


def slow_server(port: int, gate: Path, trace: Path, *extra: str) -> list[str]:
    script = [sys.executable, str(HERE / "slow_server.py"), "--port", str(port)]
    return [*script, "--ground-gate", str(gate), "--trace-dir", str(trace), *extra]


@pytest.mark.slow
@pytest.mark.parametrize("stop", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_sigterm_loses_no_accepted_request(kitti_png, tmp_path, stop):
    """SIGTERM, and a hang-up (SIGHUP; before: the process died at once, exit -1): intake
    closes, every accepted request gets its 200, then a clean exit 0."""
    port, n = free_port(), 6
    url = f"http://127.0.0.1:{port}"
    gate, trace = tmp_path / "gate", tmp_path / "trace"
    trace.mkdir()
    proc = start(slow_server(port, gate, trace, "--max-batch-size", "2"), port)
    try:
        threads, results = post_all(url, data_url(kitti_png), n)
        until(lambda: len(prepared(trace)) == n, "every request accepted and prepared")
        proc.send_signal(stop)
        until_not_ready(url)  # intake is closed while draining: 503, then no listener
        gate.touch()  # the model runs what was accepted
        for t in threads:
            t.join(60)
        output = proc.communicate(timeout=60)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert results == [(200, f"r{i}") for i in range(n)], (results, output[-3000:])
    assert proc.returncode == 0, output[-3000:]
    assert "Traceback" not in output, output[-3000:]


@pytest.mark.slow
def test_sigterm_drains_every_worker(kitti_png, tmp_path):
    """``--workers 2``: both worker processes hold accepted requests and mid-answer chats when
    SIGTERM reaches the supervisor; every request gets its 200 and every chat its
    ``response.done`` "completed", then 1001 (before: uvicorn's plain workers closed the chats
    with 1012 at once)."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    gate, trace = tmp_path / "gate", tmp_path / "trace"
    trace.mkdir()
    extra = ["--workers", "2", "--max-batch-size", "1", "--step-gate", str(tmp_path / "gate")]
    proc = start(slow_server(port, gate, trace, *extra), port)
    image, chat_image = data_url(kitti_png), data_url(_tiny_png())

    def held_by(prefix: str) -> set[int]:
        return {pid for text, pid in prepared(trace).items() if text.startswith(prefix)}

    async def run() -> tuple[list[httpx.Response], list[tuple[list[str], int | None]]]:
        posts: list[asyncio.Task[httpx.Response]] = []
        chats: list[Any] = []
        limits = httpx.Limits(max_keepalive_connections=0)  # a connection per request
        async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
            # connections land on either worker: open more until both hold both kinds
            while (len(held_by("r")) < 2 or len(held_by("c")) < 2) and len(posts) < 48:
                for _ in range(2):
                    body = {"image": image, "prompt": {"text": f"r{len(posts)}"}}
                    posts.append(asyncio.create_task(client.post("/ground", json=body)))
                    chats.append(await open_chat(port, chat_image, f"c{len(chats)}"))
                n = len(posts) + len(chats)
                await asyncio.to_thread(until, lambda n=n: len(prepared(trace)) == n, "prepared")
            proc.send_signal(signal.SIGTERM)
            await asyncio.to_thread(until_not_ready, url)
            gate.touch()  # the held batches and chat steps run
            ends = await asyncio.gather(*(chat_to_the_end(chat) for chat in chats))
            return list(await asyncio.gather(*posts)), ends

    try:
        until(lambda: ready_workers(trace) == 2, "both workers ready")
        responses, ends = asyncio.run(run())
        output = proc.communicate(timeout=90)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert len(held_by("r")) == len(held_by("c")) == 2, output[-3000:]
    assert [r.status_code for r in responses] == [200] * len(responses), output[-3000:]
    labels = [r.json()["detections"][0]["label"] for r in responses]
    assert labels == [f"r{i}" for i in range(len(responses))]
    for kinds, code in ends:
        assert kinds[-1] == "completed" and code == 1001, (kinds, code, output[-3000:])
    assert proc.returncode == 0, output[-3000:]
    assert "Traceback" not in output, output[-3000:]


async def open_chat(port: int, image: str, text: str) -> Any:
    """A chat session whose question is in (its answer may be held by the step gate)."""
    chat = await websockets.connect(f"ws://127.0.0.1:{port}/chat", max_size=None)
    await chat.recv()  # session.created
    await chat.send(json.dumps({"type": "session.update", "image": image}))
    await chat.recv()
    await chat.send(json.dumps({"type": "chat.message", "request_id": "1", "text": text}))
    await chat.send(json.dumps({"type": "ping"}))  # frames are handled in order: once
    assert json.loads(await chat.recv())["type"] == "pong"  # pong, the question is in
    return chat


async def chat_to_the_end(chat: Any) -> tuple[list[str], int | None]:
    """The frame types (a done frame as its status) up to the close, and the close code."""
    kinds = []
    with contextlib.suppress(websockets.ConnectionClosed):
        async for text in chat:
            frame = json.loads(text)
            kinds.append(frame["type"] if frame["type"] != "response.done" else frame["status"])
    return kinds, chat.close_code


@pytest.mark.slow
def test_llmi3d_serve_starts_serves_and_stops_cleanly(kitti_png):
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    llmi3d = Path(sys.executable).with_name("llmi3d")
    cmd = [
        str(llmi3d),
        "serve",
        "--model",
        "tiny",
        "--port",
        str(port),
        "--threads",
        "1",
        "--max-batch-size",
        "4",
    ]
    proc = start(cmd, port)
    try:
        with httpx.Client(timeout=30) as client:
            r = client.post(
                f"{url}/ground", json={"image": data_url(kitti_png), "prompt": {"text": "car"}}
            )
            bad = client.post(
                f"{url}/ground", json={"image": data_url(kitti_png), "prompt": {"text": ""}}
            )
        proc.send_signal(signal.SIGTERM)
        output = proc.communicate(timeout=60)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert r.status_code == 200 and r.json()["model"] == "llmi3d-tiny"
    assert bad.status_code == 422
    assert proc.returncode == 0, output[-3000:]


@pytest.mark.slow
def test_sigterm_lets_streaming_chats_finish_then_closes_1001(tmp_path):
    """8 chats are mid-answer when SIGTERM lands: readiness turns 503 while the listener is
    still open, every answer ends with response.done "completed", then the socket closes 1001
    (before: 1012 at once, no response.done)."""
    port, n = free_port(), 8
    url = f"http://127.0.0.1:{port}"
    gate = tmp_path / "steps-may-run"
    cmd = [sys.executable, str(HERE / "slow_server.py"), "--port", str(port), "--delay", "0"]
    proc = start([*cmd, "--step-gate", str(gate)], port)
    image = data_url(_tiny_png())

    async def run() -> tuple[int, list[tuple[list[str], int | None]]]:
        chats = [await open_chat(port, image, f"q{i}") for i in range(n)]
        proc.send_signal(signal.SIGTERM)
        async with httpx.AsyncClient() as client:  # the drain waits for the gated answers
            ready = await client.get(f"{url}/health/ready", timeout=10)
            while ready.status_code == 200:
                ready = await client.get(f"{url}/health/ready", timeout=10)
        gate.touch()
        ends = await asyncio.gather(*(chat_to_the_end(chat) for chat in chats))
        return ready.status_code, ends

    try:
        ready_status, ends = asyncio.run(run())
        output = proc.communicate(timeout=60)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert ready_status == 503
    for kinds, code in ends:
        assert kinds[-1] == "completed", (kinds, output[-2000:])
        assert code == 1001
    assert proc.returncode == 0, output[-3000:]


def _tiny_png() -> bytes:
    import cv2
    import numpy as np

    return cv2.imencode(".png", np.full((48, 64, 3), 90, np.uint8))[1].tobytes()
