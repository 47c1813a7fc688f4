"""Ray Serve (service/ray_serve.py): ``llmi3d serve --ray`` on a local single-node cluster, CPU.

One server for the module: ``llmi3d serve --ray --replicas 2 --model tiny`` (it starts its own
local Ray). The tests reach it through Ray's HTTP proxy, join its cluster to kill a replica, and
end it with SIGTERM. The gateway's retry rule is also checked without Ray (fake streams).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

pytest.importorskip("ray.serve", reason="Ray Serve is not installed: pip install 'llmi3d[ray]'")

import ray
import websockets
from ray import serve
from ray.exceptions import ActorDiedError
from ray.serve.exceptions import BackPressureError
from servicekit import KITTI_K, REPO, data_url, free_port

from service import ray_serve
from service.ray_serve import REPLICA_HEADER, RayOptions, open_response
from service.settings import Settings

pytestmark = pytest.mark.slow
CLIENTS = 8


@dataclass
class RayServer:
    url: str
    proc: subprocess.Popen[str]
    log: Path


@contextlib.contextmanager
def ray_serve_process(log: Path, *flags: str, replicas: int) -> Iterator[RayServer]:
    """``llmi3d serve --ray FLAGS --model tiny`` until ``replicas`` replicas answer."""
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("LLMI3D_", "RAY_"))}
    cmd = [str(Path(sys.executable).with_name("llmi3d")), "serve", "--ray", *flags]
    cmd += ["--model", "tiny", "--port", str(port), "--threads", "1", "--num-cpus", "0.5"]
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=out, stderr=subprocess.STDOUT)
    server = RayServer(f"http://127.0.0.1:{port}", proc, log)
    try:
        names = set()
        end = time.monotonic() + 240
        while len(names) < replicas:  # loaded and answering
            assert proc.poll() is None and time.monotonic() < end, log.read_text()[-4000:]
            try:
                r = httpx.get(f"{server.url}/health/ready", timeout=10)
                if r.status_code == 200:
                    names.add(r.headers[REPLICA_HEADER])
            except httpx.TransportError:
                time.sleep(1)
        yield server
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(120)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(30)


@pytest.fixture(scope="module")
def ray_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RayServer]:
    log = tmp_path_factory.mktemp("ray") / "serve.log"
    with ray_serve_process(log, "--replicas", "2", replicas=2) as server:
        address = re.search(r"Ray cluster at (\S+)", log.read_text()).group(1)
        ray.init(address=address, log_to_driver=False)  # join its cluster (to kill a replica)
        try:
            yield server
        finally:
            ray.shutdown()  # disconnects; the cluster belongs to the server process


def ground_body(kitti_png: bytes, text: str = "the car") -> dict[str, Any]:
    return {"image": data_url(kitti_png), "camera": KITTI_K, "prompt": {"text": text}}


def test_requests_spread_over_both_replicas(ray_server: RayServer, kitti_png: bytes) -> None:
    body = ground_body(kitti_png)

    def one(_: int) -> httpx.Response:
        return httpx.post(f"{ray_server.url}/ground", json=body, timeout=60)

    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(CLIENTS) as pool:
        responses = list(pool.map(one, range(4 * CLIENTS)))
    assert [r.status_code for r in responses] == [200] * len(responses)
    assert all(r.json()["model"] == "llmi3d-tiny" for r in responses)
    names = {r.headers[REPLICA_HEADER] for r in responses}
    assert len(names) == 2, names
    # Twin: bad input is the replica's own problem document, passed through the gateway.
    bad = httpx.post(f"{ray_server.url}/ground", json={**body, "image": "data:image/png;base64,AA"})
    assert bad.status_code == 400
    assert bad.headers["content-type"].startswith("application/problem+json")
    assert bad.headers[REPLICA_HEADER] in names


def test_chat_websocket_through_the_gateway(ray_server: RayServer, kitti_png: bytes) -> None:
    async def chat() -> tuple[dict[str, Any], list[dict[str, Any]]]:
        url = ray_server.url.replace("http://", "ws://") + "/chat"
        async with websockets.connect(url, max_size=None) as ws:
            assert json.loads(await ws.recv())["type"] == "session.created"
            question = {"type": "chat.message", "text": "where is the car?", "request_id": "1"}
            await ws.send(json.dumps(question))  # twin: no image yet -> an error frame
            error = json.loads(await asyncio.wait_for(ws.recv(), 30))
            update = {"type": "session.update", "image": data_url(kitti_png), "camera": KITTI_K}
            await ws.send(json.dumps(update))
            assert json.loads(await asyncio.wait_for(ws.recv(), 30))["type"] == "session.updated"
            frames: list[dict[str, Any]] = []
            for turn in ("2", "3"):  # multi-turn: the session stays on its replica
                await ws.send(json.dumps({**question, "request_id": turn}))
                while not frames or frames[-1]["type"] not in ("response.done", "error"):
                    frames.append(json.loads(await asyncio.wait_for(ws.recv(), 60)))
                if turn == "2":
                    frames.append({"type": "turn"})
            return error, frames

    error, frames = asyncio.run(chat())
    assert error["type"] == "error" and error["error"]["status"] == 400
    done = [f for f in frames if f["type"] == "response.done"]
    assert [d["request_id"] for d in done] == ["2", "3"], frames[-3:]
    assert all(d["status"] == "completed" for d in done)


def test_killing_a_replica_under_load_loses_no_accepted_request(
    ray_server: RayServer, kitti_png: bytes
) -> None:
    """8 clients in closed loop; one replica is killed (as a crash would); every request is
    answered (200) or refused with 503 + Retry-After, none hangs; the survivor keeps serving
    and Ray starts a replacement."""
    body = ground_body(kitti_png)
    results: list[Any] = []
    stop = threading.Event()

    def client() -> None:
        with httpx.Client(timeout=60) as http:
            while not stop.is_set():
                try:
                    r = http.post(f"{ray_server.url}/ground", json=body)
                    results.append((r.status_code, r.headers.get("retry-after"), r.headers))
                except Exception as exc:  # a hang or a cut connection: asserted below
                    results.append(exc)

    threads = [threading.Thread(target=client, daemon=True) for _ in range(CLIENTS)]
    for t in threads:
        t.start()
    end = time.monotonic() + 120
    while len({r[2].get(REPLICA_HEADER) for r in results if isinstance(r, tuple)}) < 2:
        assert time.monotonic() < end, results[-5:]
        time.sleep(0.05)
    before = {r[2][REPLICA_HEADER] for r in results if isinstance(r, tuple) and r[0] == 200}
    victim, survivor = sorted(before)
    ray.kill(ray_serve.replica_actor(victim), no_restart=True)
    killed_at = len(results)
    while len(results) < killed_at + 6 * CLIENTS:  # keep the load on after the kill
        assert time.monotonic() < end, results[-5:]
        time.sleep(0.05)
    stop.set()
    for t in threads:
        t.join(90)
    assert not any(t.is_alive() for t in threads), "a request hung"
    failures = [r for r in results if not isinstance(r, tuple)]
    assert failures == []
    statuses = {(status, retry is not None) for status, retry, _ in results}
    assert statuses <= {(200, False), (503, True)}, statuses
    after = [h.get(REPLICA_HEADER) for s, _, h in results[killed_at + 2 * CLIENTS :] if s == 200]
    assert survivor in after and victim not in after  # the survivor took the victim's share
    retried = sum(1 for _, _, h in results if ray_serve.ATTEMPTS_HEADER in h)
    print(f"{len(results)} requests, {retried} retried on the survivor after the kill")

    # Ray replaces the dead replica: two running again, a new one answers.
    end = time.monotonic() + 180
    names: set[str] = set()
    while len(names - before) == 0:
        assert time.monotonic() < end, "no replacement replica"
        r = httpx.get(f"{ray_server.url}/health/ready", timeout=30)
        if r.status_code == 200:
            names.add(r.headers[REPLICA_HEADER])
    status = serve.status().applications[ray_serve.APP_NAME].deployments["LLMI3DReplica"]
    assert status.replica_states.get("RUNNING") == 2, status
    assert victim not in names


def test_sigterm_drains_and_exits_0(ray_server: RayServer) -> None:
    """Last: stops the module's server."""
    ray.shutdown()
    ray_server.proc.send_signal(signal.SIGTERM)
    assert ray_server.proc.wait(120) == 0
    log = ray_server.log.read_text()
    assert "draining the replicas" in log and "drain complete" in log, log[-3000:]
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{ray_server.url}/health/live", timeout=5)


def test_autoscaling_adds_a_replica_when_the_queue_is_deep(
    tmp_path: Path, kitti_png: bytes
) -> None:
    """1..2 replicas, target 1 ongoing request each: 8 closed-loop clients keep ~8 ongoing, so
    Ray's autoscaler (upscale delay 30 s) adds the second replica while the load lasts."""
    body = ground_body(kitti_png)
    flags = ["--replicas", "1", "--max-replicas", "2", "--target-ongoing-requests", "1"]
    with ray_serve_process(tmp_path / "serve.log", *flags, replicas=1) as server:
        names: set[str] = set()
        stop = threading.Event()

        def client() -> None:
            with httpx.Client(timeout=60) as http:
                while not stop.is_set():
                    r = http.post(f"{server.url}/ground", json=body)
                    assert r.status_code == 200, r.text
                    names.add(r.headers[REPLICA_HEADER])

        threads = [threading.Thread(target=client, daemon=True) for _ in range(CLIENTS)]
        for t in threads:
            t.start()
        end = time.monotonic() + 180
        while len(names) < 2 and time.monotonic() < end and all(t.is_alive() for t in threads):
            time.sleep(0.5)
        stop.set()
        for t in threads:
            t.join(60)
    assert len(names) == 2, server.log.read_text()[-3000:]


# ---- without a cluster -----------------------------------------------------------------------


class FakeStream:
    """A replica call's messages, in order; an exception among them is raised in its turn."""

    def __init__(self, *items: dict[str, Any] | BaseException) -> None:
        self.items = list(items)

    def __aiter__(self) -> FakeStream:
        return self

    async def __anext__(self) -> dict[str, Any]:
        if not self.items:
            raise StopAsyncIteration
        item = self.items.pop(0)
        if isinstance(item, BaseException):
            raise item
        return item


START = {"type": "http.response.start", "status": 200, "headers": []}


def body(data: bytes, more: bool = False) -> dict[str, Any]:
    return {"type": "http.response.body", "body": data, "more_body": more}


def test_a_request_whose_replica_dies_is_retried_on_another() -> None:
    """Lost before its start, or after its start but before its body ends (before: the
    client got the start and then a cut connection): retried, the whole answer read."""
    streams = iter(
        [
            FakeStream(ActorDiedError()),
            FakeStream(START, body(b"{", more=True), ActorDiedError()),
            FakeStream(START, body(b"{", more=True), body(b"}")),
        ]
    )
    first, chunks, rest, attempts = asyncio.run(open_response(lambda: next(streams), retries=2))
    assert first == START and b"".join(chunks) == b"{}" and rest is None and attempts == 3


def test_an_event_stream_is_answered_as_it_comes() -> None:
    sse = {**START, "headers": [(b"content-type", b"text/event-stream; charset=utf-8")]}
    stream = FakeStream(sse, body(b"data: 1\n\n", more=True))
    first, chunks, rest, attempts = asyncio.run(open_response(lambda: stream, retries=2))
    assert first == sse and chunks == [] and rest is stream and attempts == 1


def test_no_replica_left_is_a_503_not_a_500() -> None:
    """Twin: every replica lost, or Ray's queue full -> None (the gateway answers 503)."""
    lost = asyncio.run(open_response(lambda: FakeStream(ActorDiedError()), retries=2))
    assert lost == (None, [], None, 3)
    full = asyncio.run(open_response(lambda: FakeStream(BackPressureError(9, 8)), retries=2))
    assert full == (None, [], None, 1)


def test_ray_options_map_to_serve_deployment_options() -> None:
    settings = Settings(model="tiny", max_batch_size=4, drain_timeout_s=10, max_queue=32)
    fixed = RayOptions(replicas=2, num_gpus=1).deployment_options(settings)
    assert fixed["num_replicas"] == 2 and "autoscaling_config" not in fixed
    assert fixed["ray_actor_options"] == {"num_cpus": 1.0, "num_gpus": 1}
    assert fixed["graceful_shutdown_timeout_s"] > 2 * settings.drain_timeout_s
    scaled = RayOptions(replicas=1, max_replicas=4).deployment_options(settings)
    assert scaled["autoscaling_config"] == {
        "min_replicas": 1,
        "max_replicas": 4,
        "target_ongoing_requests": 4,  # the batch size: one full batch waiting per replica
    }
    assert "num_replicas" not in scaled
    with pytest.raises(ValueError, match="max_replicas 1 < replicas 2"):
        RayOptions(replicas=2, max_replicas=1)
    with pytest.raises(ValueError, match="replicas must be >= 1"):
        RayOptions(replicas=0)


def test_serve_ray_with_bad_options_exits_2_before_starting_ray() -> None:
    llmi3d = Path(sys.executable).with_name("llmi3d")
    for bad in (["--replicas", "0"], ["--replicas", "3", "--max-replicas", "2"]):
        result = subprocess.run(
            [str(llmi3d), "serve", "--ray", "--model", "tiny", *bad],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert result.returncode == 2, result.stdout + result.stderr
        assert "invalid Ray option" in result.stderr + result.stdout
        assert "Ray cluster at" not in result.stderr + result.stdout
