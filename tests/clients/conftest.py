"""Fixtures of the client tests: a live loopback server with the `tiny` model.

The KITTI frame comes from ``tests/conftest.py`` (``kitti_frame``); helpers that build
responses live in ``client_helpers.py``.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass

import pytest


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class LiveServer:
    url: str
    api_key: str


@pytest.fixture(scope="session")
def live_server() -> Iterator[LiveServer]:
    """`service.main:create_app` with the `tiny` model under uvicorn in a thread (loopback).

    Auth is on (one key), so the tests exercise the SDK's and the page's key handling.
    """
    uvicorn = pytest.importorskip("uvicorn")
    from service.main import create_app
    from service.settings import Settings

    api_key = "test-key-123"
    settings = Settings(model="tiny", api_keys=[api_key], max_wait_ms=1.0)
    app = create_app(settings=settings)
    port = free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="uvicorn-test", daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    import httpx

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/health/ready", timeout=1).status_code == 200:
                break
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    else:
        server.should_exit = True
        pytest.fail("the test server did not become ready in 60 s")
    yield LiveServer(url, api_key)
    server.should_exit = True
    thread.join(timeout=30)
