"""The audit's signal check (``bench/audit.py --signals``): each signal sent to a fresh
``llmi3d serve``, then ``/health/live``; recorded, not a target."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

import batching  # bench/batching.py: starts `llmi3d serve`
import httpx

# ---- signals ---------------------------------------------------------------------------------


def signal_check(model: str, log_dir: Path, signals: tuple[int, ...]) -> dict[str, Any]:
    """Each signal to a fresh ``llmi3d serve``: does it still answer /health/live after?"""
    outcomes: dict[str, Any] = {}
    for number in signals:
        name = signal.Signals(number).name
        # an ignored signal stays ignored in the child (under nohup, SIGHUP): start it default
        inherited = signal.signal(number, signal.SIG_DFL)
        try:
            server = batching.start_ours(model, 8, 5.0, 1, log_dir)
        finally:
            signal.signal(number, inherited)
        try:
            os.kill(server.proc.pid, number)
            time.sleep(2.0)
            exit_code = server.proc.poll()
            try:
                live = httpx.get(server.base + "/health/live", timeout=10).status_code
            except httpx.HTTPError as exc:
                live = type(exc).__name__
            outcomes[name] = {"exit_code": exit_code, "health_live_after": live}
        finally:
            server.stop()
    return outcomes
