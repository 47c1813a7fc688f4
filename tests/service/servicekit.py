"""Helpers for the service tests: a real uvicorn server on loopback, an ASGI client, data URLs.

- ``live_server``: the ``tiny`` model behind uvicorn in a background thread, on a free
  loopback port (module-scoped default); ``serve(...)`` starts one with other settings or a
  wrapped grounder for a single test.
- ``asgi_app``: an app driven through ``httpx.ASGITransport`` (no sockets) for fast checks.
- ``kitti_png``: the KITTI frame's PNG bytes from ``../shared/data/kitti_000007``
  (``LLMI3D_SHARED_DATA`` overrides the data folder).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import socket
import struct
import threading
import time
import zlib
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import uvicorn
from fastapi import FastAPI

from service.clock import Clock
from service.main import create_app
from service.server import DrainingServer, uvicorn_options
from service.settings import Settings
from tests.shared_data import shared_data_dir

REPO = Path(__file__).resolve().parents[2]
KITTI_K = {"fx": 721.5377, "fy": 721.5377, "cx": 609.5593, "cy": 172.854}  # P2 of frame 000007


def shared_data() -> Path:
    return shared_data_dir()


def tiny_settings(**overrides: Any) -> Settings:
    """Settings for tests: the tiny model, one torch thread (the CI box has two cores)."""
    values: dict[str, Any] = {"model": "tiny", "threads": 1, "log_level": "warning"}
    values.update(overrides)
    return Settings(**values)


def data_url(data: bytes, media: str = "image/png") -> str:
    return f"data:{media};base64,{base64.b64encode(data).decode()}"


# ---- a clock the test moves ----------------------------------------------------------------


class ManualClock(Clock):
    """``service.clock.Clock`` that stands still until ``advance``: a deadline or an idle timeout
    passes when the test says so, whatever the machine's speed. Thread-safe (the server's
    event loop runs in another thread)."""

    def __init__(self, start: float = 1000.0) -> None:
        self._now = start
        self._lock = threading.Lock()
        self._timers: list[tuple[float, asyncio.AbstractEventLoop, asyncio.Future[None]]] = []

    def __call__(self) -> float:
        with self._lock:
            return self._now

    async def sleep_until(self, when: float) -> None:
        loop = asyncio.get_running_loop()
        future: asyncio.Future[None] = loop.create_future()
        with self._lock:
            if when <= self._now:
                return
            self._timers.append((when, loop, future))
        await future

    def advance(self, seconds: float) -> None:
        with self._lock:
            self._now += seconds
            due = [timer for timer in self._timers if timer[0] <= self._now]
            self._timers = [timer for timer in self._timers if timer[0] > self._now]
        for _, loop, future in due:
            loop.call_soon_threadsafe(_wake, future)

    def waiting(self) -> int:
        """Timers not yet due (e.g. requests waiting on their deadline)."""
        with self._lock:
            return sum(1 for _, _, future in self._timers if not future.done())


def _wake(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


def until(condition: Any, what: str, guard_s: float = 60.0) -> None:
    """Wait for an event the test cannot be told of directly (a guard, not a time window:
    the test's outcome never depends on how long it takes)."""
    end = time.monotonic() + guard_s
    while not condition():
        if time.monotonic() > end:
            raise AssertionError(f"never happened: {what}")
        time.sleep(0.005)


# ---- a real uvicorn server in a thread ---------------------------------------------------


@dataclass
class LiveServer:
    app: FastAPI
    url: str
    server: uvicorn.Server
    thread: threading.Thread
    api_key: str | None = None  # the key its settings hold, for tests that pass one

    @property
    def ws_url(self) -> str:
        return self.url.replace("http://", "ws://") + "/chat"

    def call(self, coro: Any, timeout: float = 10.0) -> Any:
        """Run a coroutine on the server's event loop (e.g. a shutdown hook)."""
        loop = self.app.state.chat.loop
        return asyncio.run_coroutine_threadsafe(coro, loop).result(timeout)

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=kwargs.pop("timeout", 60), **kwargs)

    def async_client(self, **kwargs: Any) -> httpx.AsyncClient:
        limits = httpx.Limits(max_connections=256, max_keepalive_connections=256)
        return httpx.AsyncClient(
            base_url=self.url, timeout=kwargs.pop("timeout", 60), limits=limits, **kwargs
        )

    def metric(self, name: str, **labels: str) -> float:
        """One sample of the app's registry (0 when absent)."""
        value = self.app.state.metrics.registry.get_sample_value(name, labels or None)
        return float(value or 0.0)


def _free_socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    return sock


def free_port() -> int:
    """A loopback port free now, for a server started in another process."""
    with _free_socket() as sock:
        return sock.getsockname()[1]


@contextlib.contextmanager
def serve(
    settings: Settings | None = None,
    grounder: Any = None,
    log_level: str = "warning",
    clock: Clock | None = None,
    **uvicorn_overrides: Any,
) -> Iterator[LiveServer]:
    """uvicorn as ``llmi3d serve`` runs it (service/server.py: limits, draining) on a free
    loopback port in a thread; yields once /health/ready is 200. The one live server of the
    service tests: ``clock`` (a ``ManualClock``) times its deadlines and idle sessions,
    ``uvicorn_overrides`` replace uvicorn options (e.g. ``ws_max_size``)."""
    settings = settings or tiny_settings()
    app = create_app(settings, grounder=grounder, clock=clock)
    sock = _free_socket()
    port = sock.getsockname()[1]
    options = {
        **uvicorn_options(settings),
        "log_level": log_level,
        "timeout_graceful_shutdown": 5,
        **uvicorn_overrides,
    }
    server = DrainingServer(uvicorn.Config(app, lifespan="on", **options))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    live = LiveServer(app=app, url=f"http://127.0.0.1:{port}", server=server, thread=thread)
    try:
        wait_ready(live.url)
        yield live
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()


def wait_ready(url: str, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        with contextlib.suppress(httpx.HTTPError):
            if httpx.get(f"{url}/health/ready", timeout=2).status_code == 200:
                return
        time.sleep(0.05)
    raise TimeoutError(f"server at {url} did not become ready in {timeout} s")


@contextlib.asynccontextmanager
async def asgi_client(app: FastAPI) -> AsyncIterator[httpx.AsyncClient]:
    """Run the app's lifespan, wait for readiness, yield an ASGITransport client."""
    async with app.router.lifespan_context(app):
        end = time.monotonic() + 60
        while app.state.status == "loading" and time.monotonic() < end:
            await _sleep(0.01)
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://asgi") as client:
            yield client


async def _sleep(seconds: float) -> None:
    import anyio

    await anyio.sleep(seconds)


# ---- problem+json, metrics text, crafted images --------------------------------------------


def assert_problem(response: httpx.Response, status: int) -> dict[str, Any]:
    """The response is an RFC 9457 problem with ``status`` and the echoed request id."""
    assert response.status_code == status, (response.status_code, response.text[:500])
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert {"type", "title", "status", "detail", "request_id"} <= set(body), body
    assert body["status"] == status
    assert isinstance(body["detail"], str)
    assert body["request_id"] == response.headers["x-request-id"]
    if "errors" in body:
        for error in body["errors"]:
            assert set(error) == {"loc", "msg", "type"}, error
    return body


def metric_samples(text: str, name: str) -> dict[str, float]:
    """``{label-string: value}`` of one metric in the Prometheus text format."""
    samples = {}
    for line in text.splitlines():
        if line.startswith(name + "{") or line.startswith(name + " "):
            key, _, value = line.rpartition(" ")
            samples[key[len(name) :]] = float(value)
    return samples


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(kind + payload) & 0xFFFFFFFF
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", crc)


def crafted_png(width: int, height: int, rows: int | None = None, colour_type: int = 0) -> bytes:
    """A PNG whose header claims ``width x height``; ``rows`` zero rows of 8-bit data follow
    (all of them by default: a real, highly compressible image)."""
    channels = {0: 1, 2: 3}[colour_type]
    ihdr = struct.pack(">IIBBBBB", width, height, 8, colour_type, 0, 0, 0)
    n_rows = height if rows is None else rows
    raw = (b"\x00" + b"\x00" * (width * channels)) * n_rows  # filter byte + pixels per row
    return (
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", zlib.compress(raw, 9))
        + png_chunk(b"IEND", b"")
    )


Gate = Path | threading.Event  # a file that appears (another process) or an event


def _wait(gate: Gate | None) -> None:
    if isinstance(gate, threading.Event):
        gate.wait()
    while isinstance(gate, Path) and not gate.exists():
        time.sleep(0.01)


class SlowGrounder:
    """Wraps a Grounder: records what ``prepare`` saw (``prepared``); ``ground`` sleeps
    ``delay`` s first (or, with ``ground_gate``, waits until the gate opens) and records the
    labels it started (``entered``) and ran; chat decoding steps sleep ``step_delay`` s or
    wait for ``step_gate``."""

    def __init__(
        self,
        inner: Any,
        delay: float = 0.0,
        step_gate: Gate | None = None,
        ground_gate: Gate | None = None,
        step_delay: float = 0.0,
    ) -> None:
        self.inner = inner
        self.delay = delay
        self.step_gate = step_gate
        self.ground_gate = ground_gate
        self.step_delay = step_delay
        self.prepared: list[Any] = []  # the GroundingInput of every prepare call
        self.name = inner.name
        self.config = inner.config
        self.entered: list[str] = []  # labels of batches that reached ground(), gate or not
        self.ran: list[str] = []
        self.batches: list[int] = []
        self.lock = threading.Lock()

    def __getattr__(self, name: str) -> Any:  # tokenizer, device, answer, ...: the inner one's
        return getattr(self.inner, name)

    def prepare(self, item: Any) -> Any:
        self.prepared.append(item)
        return self.inner.prepare(item)

    def ground(self, batch: list[Any]) -> list[Any]:
        if batch and batch[0].label == "warm-up":
            return self.inner.ground(batch)
        with self.lock:
            self.entered.extend(item.label for item in batch)
        _wait(self.ground_gate)
        time.sleep(self.delay)
        with self.lock:
            self.ran.extend(item.label for item in batch)
            self.batches.append(len(batch))
        return self.inner.ground(batch)

    def step(self, live: list[Any]) -> Any:
        _wait(self.step_gate)
        time.sleep(self.step_delay)
        return self.inner.step(live)
