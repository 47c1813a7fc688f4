"""Service fixtures: a real uvicorn server on loopback, an in-process ASGI client, KITTI bytes.

- ``live_server``: the ``tiny`` model behind uvicorn in a background thread on a free loopback
  port (module-scoped); ``servicekit.serve(...)`` starts one with other settings or a wrapped
  grounder for a single test.
- ``make_app`` + ``servicekit.asgi_client``: an app driven through ``httpx.ASGITransport``.
- ``kitti_png``: the KITTI frame's PNG bytes from ``../shared/data/kitti_000007``
  (``LLMI3D_SHARED_DATA`` overrides the data folder).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from fastapi import FastAPI
from servicekit import LiveServer, data_url, serve, shared_data, tiny_settings

from service.main import create_app


@pytest.fixture(scope="session")
def kitti_png() -> bytes:
    path = shared_data() / "kitti_000007" / "000007.png"
    if not path.is_file():
        pytest.skip(f"KITTI frame not found at {path} (set LLMI3D_SHARED_DATA)")
    return path.read_bytes()


@pytest.fixture(scope="session")
def kitti_url(kitti_png: bytes) -> str:
    return data_url(kitti_png)


@pytest.fixture(scope="session")
def tiny_grounder() -> Any:
    from model.pipeline.grounder import Grounder

    return Grounder.from_pretrained("tiny")


@pytest.fixture(scope="module")
def live_server(tiny_grounder: Any) -> Iterator[LiveServer]:
    with serve(tiny_settings(max_wait_ms=20), grounder=tiny_grounder) as live:
        yield live


# ---- in-process ASGI ----------------------------------------------------------------------


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


@pytest.fixture
def make_app(tiny_grounder: Any) -> Callable[..., FastAPI]:
    """``make_app(**settings)``: an app around the shared tiny grounder."""

    def make(grounder: Any = None, **overrides: Any) -> FastAPI:
        return create_app(tiny_settings(**overrides), grounder=grounder or tiny_grounder)

    return make
