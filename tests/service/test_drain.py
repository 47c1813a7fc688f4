"""Graceful shutdown (DESIGN section 6): SIGTERM -> accepted requests finish -> exit 0.

The servers here are real processes: ``slow_server.py`` (``uvicorn.run`` with a slowed tiny
model, so requests are still queued and running when SIGTERM lands) and ``llmi3d serve``.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import pytest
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
