"""Fixtures of the client tests: the one live test server (``tests/service/servicekit.serve``:
uvicorn as ``llmi3d serve`` runs it, the ``tiny`` model on loopback), here with an API key.

The KITTI frame comes from ``tests/conftest.py`` (``kitti_frame``); helpers that build
responses live in ``client_helpers.py``.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from tests.service.servicekit import LiveServer, serve, tiny_settings


@pytest.fixture(scope="session")
def live_server() -> Iterator[LiveServer]:
    """Auth is on (one key), so the tests exercise the SDK's and the page's key handling."""
    from model.pipeline.grounder import Grounder

    api_key = "test-key-123"
    settings = tiny_settings(api_keys=[api_key], max_wait_ms=1.0)
    with serve(settings, grounder=Grounder.from_pretrained("tiny")) as live:
        live.api_key = api_key
        yield live
