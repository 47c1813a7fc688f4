"""Graceful shutdown (DESIGN section 6): SIGTERM -> accepted requests finish -> exit 0.

The servers here are real processes: ``slow_server.py`` (``uvicorn.run`` with a slowed tiny
model, so requests are still queued and running when SIGTERM lands) and ``llmi3d serve``.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets
from servicekit import REPO, data_url, metric_samples, wait_ready

HERE = Path(__file__).resolve().parent


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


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


def post_all(url: str, image: str, n: int) -> tuple[list[threading.Thread], list[object]]:
    results: list[object] = [None] * n

    def one(i: int) -> None:
        try:
            with httpx.Client(timeout=60) as client:
                r = client.post(f"{url}/ground", json={"image": image, "prompt": {"text": f"r{i}"}})
                results[i] = (r.status_code, r.json().get("detections", [{}])[0].get("label"))
        except Exception as exc:  # recorded, asserted below
            results[i] = exc

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    return threads, results


def wait_inflight(url: str, n: int, timeout: float = 30) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        text = httpx.get(f"{url}/metrics", timeout=5).text
        if metric_samples(text, "llmi3d_inflight_requests").get("", 0) >= n:
            return
        time.sleep(0.02)
    raise AssertionError(f"{n} requests never got in flight")


@pytest.mark.slow
def test_sigterm_loses_no_accepted_request(kitti_png):
    port, n = free_port(), 6
    url = f"http://127.0.0.1:{port}"
    cmd = [
        sys.executable,
        str(HERE / "slow_server.py"),
        "--port",
        str(port),
        "--delay",
        "0.3",
        "--max-batch-size",
        "2",
    ]
    proc = start(cmd, port)
    try:
        threads, results = post_all(url, data_url(kitti_png), n)
        wait_inflight(url, n)  # all n accepted: read, queued or running (>= 0.9 s of work)
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.2)
        with pytest.raises(httpx.TransportError):  # intake is closed while draining
            httpx.get(f"{url}/health/ready", timeout=2)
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

    async def session(i: int) -> Any:
        chat = await websockets.connect(f"ws://127.0.0.1:{port}/chat", max_size=None)
        await chat.recv()  # session.created
        await chat.send(json.dumps({"type": "session.update", "image": image}))
        await chat.recv()
        await chat.send(json.dumps({"type": "chat.message", "request_id": "1", "text": f"q{i}"}))
        await chat.send(json.dumps({"type": "ping"}))  # frames are handled in order: once
        assert json.loads(await chat.recv())["type"] == "pong"  # pong, the question is in
        return chat

    async def to_the_end(chat: Any) -> tuple[list[str], int | None]:
        kinds = []
        with contextlib.suppress(websockets.ConnectionClosed):
            async for text in chat:
                frame = json.loads(text)
                kinds.append(frame["type"] if frame["type"] != "response.done" else frame["status"])
        return kinds, chat.close_code

    async def run() -> tuple[int, list[tuple[list[str], int | None]]]:
        chats = [await session(i) for i in range(n)]
        proc.send_signal(signal.SIGTERM)
        async with httpx.AsyncClient() as client:  # the drain waits for the gated answers
            ready = await client.get(f"{url}/health/ready", timeout=10)
            while ready.status_code == 200:
                ready = await client.get(f"{url}/health/ready", timeout=10)
        gate.touch()
        ends = await asyncio.gather(*(to_the_end(chat) for chat in chats))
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
