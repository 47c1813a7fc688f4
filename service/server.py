"""uvicorn, hardened: limits below the app and a shutdown that lets chat answers finish.

The app's own checks start once uvicorn has parsed a request head; before that uvicorn accepts
any header size or count and waits forever for a head that never ends. ``LimitedHttpProtocol``
(uvicorn's httptools protocol) adds, from ``Settings``:

- ``max_header_bytes`` (request line + headers) and ``max_header_count``: 431 when over;
- ``header_timeout_s``: a connection that has not finished its request head in time gets 408 and
  is closed (also between keep-alive requests once the next head has begun);
- its own parse errors as RFC 9457 ``application/problem+json``, not uvicorn's text/plain.

``max_connections`` is uvicorn's ``limit_concurrency`` (past it: 503 problem+json with
Retry-After). ``DrainingServer`` turns readiness off and drains WebSocket chats (running answers
end with ``response.done``, then close 1001) *before* uvicorn closes its listeners and fails
WebSockets with 1012; with ``--workers N`` every worker process is one (``DrainingMultiprocess``).

    run_server("service.main:create_app", settings, factory=True)   # what `llmi3d serve` does
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import signal
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import httptools
import uvicorn
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
from uvicorn.supervisors import multiprocess as uvicorn_multiprocess
from uvicorn.supervisors.multiprocess import Multiprocess, Process

from service.settings import Settings

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class HeadLimits:
    max_bytes: int  # request line + header names and values
    max_count: int
    timeout_s: float

    @classmethod
    def from_settings(cls, settings: Settings) -> HeadLimits:
        return cls(settings.max_header_bytes, settings.max_header_count, settings.header_timeout_s)


class _HeadTooLarge(Exception):
    pass


class _Overloaded(Exception):
    pass


def _problem_bytes(status: int, title: str, detail: str, retry_after: int | None = None) -> bytes:
    body = json.dumps(
        {"type": "about:blank", "title": title, "status": status, "detail": detail}
    ).encode()
    retry = f"retry-after: {retry_after}\r\n" if retry_after is not None else ""
    return (
        f"HTTP/1.1 {status} {title}\r\n"
        "content-type: application/problem+json\r\n"
        f"content-length: {len(body)}\r\n"
        f"{retry}connection: close\r\n\r\n"
    ).encode() + body


class LimitedHttpProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with head limits, a head timeout and problem+json errors."""

    def __init__(self, *args: Any, limits: HeadLimits, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.limits = limits
        self._head_bytes = 0
        self._head_count = 0
        self._head_too_large = False
        self._overloaded = False
        self._head_timer: asyncio.TimerHandle | None = None

    # ---- the head timer ----

    def _arm_head_timer(self) -> None:
        self._disarm_head_timer()
        self._head_timer = self.loop.call_later(self.limits.timeout_s, self._on_head_timeout)

    def _disarm_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _on_head_timeout(self) -> None:
        self._head_timer = None
        if self.transport.is_closing():
            return
        detail = f"the request head did not arrive within {self.limits.timeout_s:g} s"
        self.transport.write(_problem_bytes(408, "Request Timeout", detail))
        self.transport.close()

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_head_timer()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        # Idle keep-alive is uvicorn's own timeout; this one bounds the next head once it begins.
        if self._head_timer is None and (self.cycle is None or self.cycle.response_complete):
            self._arm_head_timer()
        super().data_received(data)

    # ---- head size and count (parser callbacks) ----

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._head_bytes = self._head_count = 0

    def _count(self, n_bytes: int, headers: int = 0) -> None:
        self._head_bytes += n_bytes
        self._head_count += headers
        if self._head_bytes > self.limits.max_bytes or self._head_count > self.limits.max_count:
            self._head_too_large = True
            raise _HeadTooLarge  # httptools turns it into HttpParserCallbackError

    def on_url(self, url: bytes) -> None:
        self._count(len(url))
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._count(len(name) + len(value), headers=1)
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        self._disarm_head_timer()
        upgrading = self.parser.should_upgrade() and self._should_upgrade()
        limit = self.limit_concurrency
        if (
            not upgrading
            and limit is not None
            and (len(self.connections) >= limit or len(self.tasks) >= limit)
        ):
            # uvicorn's own answer here is a text/plain 503; stop parsing and send ours
            self._overloaded = True
            raise _Overloaded
        super().on_headers_complete()

    def send_400_response(self, msg: str) -> None:
        if self._overloaded:
            response = _problem_bytes(
                503,
                "Service Unavailable",
                f"the server is at its connection limit ({self.limit_concurrency}); retry shortly",
                retry_after=1,
            )
        elif self._head_too_large:
            limits = self.limits
            response = _problem_bytes(
                431,
                "Request Header Fields Too Large",
                f"the request head is over {limits.max_bytes} bytes or {limits.max_count} headers",
            )
        else:
            response = _problem_bytes(400, "Bad Request", "the request is not valid HTTP/1.1")
        self.transport.write(response)
        self.transport.close()


assert issubclass(httptools.HttpParserCallbackError, httptools.HttpParserError)


def find_app(app: Any) -> Any:
    """The FastAPI app inside uvicorn's middleware wrappers (``.app`` chains), or None."""
    from fastapi import FastAPI

    for _ in range(16):
        if isinstance(app, FastAPI):
            return app
        app = getattr(app, "app", None)
    return None


# Besides uvicorn's SIGINT and SIGTERM: a hang-up (a closed terminal, `kill -HUP`) would
# otherwise end the process at once, mid-request (Python's default), losing accepted work.
DRAIN_SIGNALS = tuple(getattr(signal, name) for name in ("SIGHUP",) if hasattr(signal, name))


class DrainingServer(uvicorn.Server):
    """``uvicorn.Server`` that drains the app (readiness off, chats finish) before its shutdown,
    on SIGINT, SIGTERM and ``DRAIN_SIGNALS``."""

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():  # as uvicorn: no signals
            with super().capture_signals():
                yield
            return
        previous = {sig: signal.signal(sig, self.handle_exit) for sig in DRAIN_SIGNALS}
        try:
            # uvicorn re-raises the signals it stopped on once it is done; ours are still
            # handled then, so a drained hang-up ends the process normally
            with super().capture_signals():
                yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        app = find_app(getattr(self.config, "loaded_app", None))
        if app is not None and not self.force_exit:
            from service.main import drain_before_close

            try:
                await drain_before_close(app)
            except Exception:
                logger.exception("draining before shutdown failed; shutting down anyway")
        await super().shutdown(sockets)


def uvicorn_options(settings: Settings) -> dict[str, Any]:
    """The uvicorn options that carry ``settings`` (limits, WebSocket frame size, shutdown)."""
    return {
        "http": functools.partial(LimitedHttpProtocol, limits=HeadLimits.from_settings(settings)),
        "limit_concurrency": settings.max_connections,
        "ws_max_size": settings.ws_max_message_bytes,
        # chats drain first (drain_timeout_s), then HTTP requests get the same again
        "timeout_graceful_shutdown": max(1, round(settings.drain_timeout_s)),
        "log_level": settings.log_level,
    }


class DrainingProcess(Process):
    """uvicorn's worker process running a ``DrainingServer`` (it is pickled into the child,
    which imports this module to run it)."""

    @property
    def server(self) -> uvicorn.Server:
        if self._server is None:
            self._server = DrainingServer(config=self.config)
        return self._server


class DrainingMultiprocess(Multiprocess):
    """uvicorn's supervisor whose workers are ``DrainingProcess``es: on SIGTERM it sends each
    worker SIGTERM, and each drains like a single server (readiness off, chats end with
    ``response.done`` then 1001, accepted requests finish) before the supervisor exits."""

    def run(self) -> None:
        # the supervisor makes its workers through this module's global (start and restarts)
        original = uvicorn_multiprocess.Process
        uvicorn_multiprocess.Process = DrainingProcess  # type: ignore[misc]
        try:
            super().run()
        finally:
            uvicorn_multiprocess.Process = original  # type: ignore[misc]


def run_server(app: Any, settings: Settings, **options: Any) -> None:
    """``uvicorn.run`` with ``uvicorn_options(settings)`` (``options`` override them): one
    ``DrainingServer``, or with ``workers`` > 1 (``app`` an import string) a supervisor of
    as many draining worker processes.
    """
    merged = {**uvicorn_options(settings), **options}
    if merged.get("workers", 1) > 1:
        if not isinstance(app, str):
            raise ValueError("several workers need the app as an import string")
        config = uvicorn.Config(app, **merged)
        DrainingMultiprocess(config, sockets=[config.bind_socket()]).run()
        return
    server = DrainingServer(uvicorn.Config(app, **merged))
    server.run()
    if not server.started:
        raise SystemExit(3)  # uvicorn.run's STARTUP_FAILURE
