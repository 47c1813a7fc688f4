"""Ray Serve deployment: ``llmi3d serve --ray --replicas N`` (optional extra ``ray``).

Two deployments in one Serve application::

    client -> Ray proxy -> LLMI3DGateway (ingress, no model) -> LLMI3DReplica x N

- ``LLMI3DReplica``: one model per replica. Each runs the project's own FastAPI app
  (``service.main.create_app``) in-process, lifespan included, so every replica has its own
  inference worker and batcher around its model, exactly as ``llmi3d serve`` does on one machine.
  Its responses carry ``x-llmi3d-replica: <replica id>``. Autoscaling follows the replicas'
  ongoing requests (their queue depth: ``target_ongoing_requests``); Ray waits for a stopping
  replica's ongoing requests, then the app's shutdown drains its worker (``drain_timeout_s``).
- ``LLMI3DGateway``: the HTTP ingress. It forwards each request to a replica through a
  streaming ``DeploymentHandle`` call. Ray's own proxy answers a request whose replica dies
  under it with a 500; the gateway instead retries it on another replica (grounding computes,
  it changes nothing, so a retry is safe) until the response is complete (an event stream:
  until it has started), and answers 503 +
  ``Retry-After`` when no replica can take it. WebSocket ``/chat`` sessions are pinned to one
  replica by one streaming call per session; client frames reach that call through a small
  ``ChatInbox`` actor. A session whose replica dies is closed with 1011 (reconnect).
"""

# No `from __future__ import annotations`: Ray Serve rewraps the gateway's route methods, and
# FastAPI must see their parameter types (Request, WebSocket) as objects, not strings.
import asyncio
import contextlib
import json
import logging
import signal
import threading
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

import ray
from fastapi import FastAPI, Request, WebSocket
from fastapi.responses import Response, StreamingResponse
from ray import serve
from ray.exceptions import RayActorError
from ray.serve.exceptions import (
    BackPressureError,
    DeploymentUnavailableError,
    ReplicaUnavailableError,
)
from ray.serve.handle import DeploymentHandle
from uvicorn.config import Config
from uvicorn.lifespan.on import LifespanOn

from service.settings import Settings

logger = logging.getLogger(__name__)

APP_NAME = "llmi3d"
REPLICA_HEADER = "x-llmi3d-replica"
ATTEMPTS_HEADER = "x-llmi3d-attempts"  # set when a request was retried on another replica
# The replica died, left or was never there: try the request on another one.
REPLICA_LOST = (RayActorError, ReplicaUnavailableError, DeploymentUnavailableError)
# ASGI scope keys that cross to the replica (the rest are this process's objects).
SCOPE_KEYS = (
    "type",
    "asgi",
    "http_version",
    "scheme",
    "method",
    "path",
    "raw_path",
    "query_string",
    "headers",
    "client",
    "server",
    "subprotocols",
)
HTTP_METHODS = ["GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"]


@dataclass(frozen=True)
class RayOptions:
    """How the model replicas are placed and scaled (``llmi3d serve --ray`` flags)."""

    replicas: int = 1  # fixed count, or the autoscaling minimum with max_replicas
    max_replicas: int = 0  # > replicas: autoscale between the two on queue depth
    target_ongoing_requests: float = 0.0  # per replica; 0 = the batch size (a full batch)
    num_cpus: float = 1.0  # per replica
    num_gpus: float = 0.0  # per replica (e.g. 1 with --device cuda)
    address: str | None = None  # join this Ray cluster; None = start a local one
    gateway_retries: int = 2  # extra replicas a request may try when its replica is lost

    def __post_init__(self) -> None:
        if self.replicas < 1:
            raise ValueError(f"replicas must be >= 1, got {self.replicas}")
        if self.max_replicas and self.max_replicas < self.replicas:
            raise ValueError(f"max_replicas {self.max_replicas} < replicas {self.replicas}")
        if self.num_cpus < 0 or self.num_gpus < 0 or self.gateway_retries < 0:
            raise ValueError("num_cpus, num_gpus and gateway_retries must be >= 0")

    def deployment_options(self, settings: Settings) -> dict[str, Any]:
        """``LLMI3DReplica.options(...)``: placement, scaling and drain for ``settings``."""
        target = self.target_ongoing_requests or settings.max_batch_size
        scaling: dict[str, Any] = {"num_replicas": self.replicas}
        if self.max_replicas > self.replicas:
            scaling = {
                "autoscaling_config": {
                    "min_replicas": self.replicas,
                    "max_replicas": self.max_replicas,
                    "target_ongoing_requests": target,
                }
            }
        return {
            **scaling,
            "ray_actor_options": {"num_cpus": self.num_cpus, "num_gpus": self.num_gpus},
            # The replica's own bounded queue decides overload (503 + Retry-After from its app);
            # chat sessions count too, as one long request each.
            "max_ongoing_requests": settings.max_queue + settings.chat_max_sessions,
            "max_queued_requests": settings.max_queue,
            # Ray waits this long for ongoing requests, then the app drains its worker.
            "graceful_shutdown_timeout_s": 2 * settings.drain_timeout_s + 5,
            "graceful_shutdown_wait_loop_s": 1.0,
            "health_check_period_s": 5.0,
        }


class ReplicaHeader:
    """ASGI middleware: every HTTP response names the replica that answered it."""

    def __init__(self, app: Any, replica: str) -> None:
        self.app, self.header = app, (REPLICA_HEADER.encode(), replica.encode())

    async def __call__(self, scope: dict[str, Any], receive: Any, send: Any) -> None:
        async def send_named(message: dict[str, Any]) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), self.header]}
            await send(message)

        await self.app(scope, receive, send_named if scope["type"] == "http" else send)


@serve.deployment
class LLMI3DReplica:
    """One model, its worker and batcher: the project's app, run in-process."""

    async def __init__(self, settings: dict[str, Any]) -> None:
        from service.main import create_app

        config = Settings(**settings)
        if not logging.getLogger().handlers:  # a fresh Ray worker: log like `llmi3d serve`
            logging.basicConfig(level=config.log_level.upper().replace("TRACE", "DEBUG"))
        self.name = serve.get_replica_context().replica_tag
        self.fastapi = create_app(config)
        self.app = ReplicaHeader(self.fastapi, self.name)
        self.lifespan = LifespanOn(Config(self.fastapi, lifespan="on"))
        await self.lifespan.startup()  # loads the model, starts the worker
        state = self.fastapi.state
        while state.status == "loading":  # Ray routes to a replica once its model is warm
            await asyncio.sleep(0.05)
        if state.status != "ready":
            raise RuntimeError(f"replica {self.name}: the model failed to load ({state.status})")
        logger.info("replica %s ready: %s", self.name, state.grounder.name)

    async def http(self, scope: dict[str, Any], body: bytes) -> AsyncIterator[dict[str, Any]]:
        """One HTTP request through the app: its ``http.response.*`` messages, in order."""
        sent: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        delivered = False

        async def receive() -> dict[str, Any]:
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            await asyncio.Event().wait()  # the gateway holds the client: never a disconnect
            raise AssertionError("unreachable")

        call = asyncio.create_task(
            self.app({**scope, "state": dict(self.lifespan.state)}, receive, sent.put)
        )
        async for message in _until_done(call, sent, last=_last_http_message):
            yield message

    async def chat(
        self, scope: dict[str, Any], inbox: Any, session: str
    ) -> AsyncIterator[dict[str, Any]]:
        """One WebSocket session through the app; client frames come from ``inbox``."""

        async def receive() -> dict[str, Any]:
            return await inbox.get.remote(session)

        sent: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        call = asyncio.create_task(
            self.app({**scope, "state": dict(self.lifespan.state)}, receive, sent.put)
        )
        async for message in _until_done(call, sent, last=lambda m: m["type"] == "websocket.close"):
            yield message

    def check_health(self) -> None:
        """Ray restarts a replica whose model failed or whose worker thread died."""
        state = self.fastapi.state
        worker = state.worker
        if state.status == "failed" or (state.status == "ready" and not worker.alive):
            raise RuntimeError(f"replica {self.name} is unhealthy ({state.status})")

    async def __del__(self) -> None:
        """Ray has let the ongoing requests finish; now drain the worker and stop."""
        await self.lifespan.shutdown()


def _last_http_message(message: dict[str, Any]) -> bool:
    return message["type"] == "http.response.body" and not message.get("more_body", False)


async def _until_done(
    call: asyncio.Task[None], sent: asyncio.Queue[dict[str, Any]], last: Any
) -> AsyncIterator[dict[str, Any]]:
    """The messages an ASGI call sends, until ``last(message)`` or the call returns."""
    try:
        while True:
            getter = asyncio.ensure_future(sent.get())
            await asyncio.wait({getter, call}, return_when=asyncio.FIRST_COMPLETED)
            if not getter.done():
                getter.cancel()
                break
            message = getter.result()
            yield message
            if last(message):
                return
        while not sent.empty():
            yield sent.get_nowait()
        call.result()  # re-raise what the app raised
    finally:
        if not call.done():
            call.cancel()


# ---- the gateway -----------------------------------------------------------------------------


@ray.remote(num_cpus=0)
class ChatInbox:
    """Client frames of the gateway's WebSocket sessions, one queue per session."""

    def __init__(self) -> None:
        self.queues: dict[str, asyncio.Queue[dict[str, Any]]] = {}

    def _queue(self, session: str) -> asyncio.Queue[dict[str, Any]]:
        return self.queues.setdefault(session, asyncio.Queue())

    async def put(self, session: str, message: dict[str, Any]) -> None:
        self._queue(session).put_nowait(message)

    async def get(self, session: str) -> dict[str, Any]:
        return await self._queue(session).get()

    async def close(self, session: str) -> None:
        queue = self.queues.pop(session, None)
        if queue is not None:  # a get() still waiting (the app stopped first) returns now
            queue.put_nowait({"type": "websocket.disconnect", "code": 1000})


def _is_event_stream(start: dict[str, Any]) -> bool:
    return any(
        key.lower() == b"content-type" and value.startswith(b"text/event-stream")
        for key, value in start.get("headers", [])
    )


async def open_response(
    start_call: Any, retries: int
) -> tuple[dict[str, Any] | None, list[bytes], Any, int]:
    """Start a streaming replica call and read its response to the body's end (an event
    stream: to its start); if its replica is lost before that, start it on another.

    Returns ``(start message, body chunks, the stream still to read or None, attempts)``, or
    ``(None, [], None, attempts)`` when no replica took it (all lost, or Ray's queue in front
    of the replicas is full). A replica that dies between its response's start and its body
    is retried too: nothing has reached the client yet.
    """
    for attempt in range(1, retries + 2):
        stream = start_call()
        try:
            start = await stream.__anext__()
            if _is_event_stream(start):  # answered as it comes; cannot be retried once begun
                return start, [], stream, attempt
            chunks = [
                message.get("body", b"")
                async for message in stream
                if message["type"] == "http.response.body"
            ]
            return start, chunks, None, attempt
        except REPLICA_LOST as exc:
            logger.warning("replica lost under a request (attempt %d): %s", attempt, exc)
        except BackPressureError:
            return None, [], None, attempt
    return None, [], None, retries + 1


async def _body(stream: Any) -> AsyncIterator[bytes]:
    async for message in stream:
        if message["type"] == "http.response.body":
            yield message.get("body", b"")


def _portable(scope: dict[str, Any]) -> dict[str, Any]:
    portable = {key: scope[key] for key in SCOPE_KEYS if key in scope}
    portable["root_path"] = ""
    portable["headers"] = [(bytes(k), bytes(v)) for k, v in scope.get("headers", [])]
    return portable


def _problem(status: int, detail: str, headers: dict[str, str]) -> Response:
    title = {413: "Content Too Large", 503: "Service Unavailable"}[status]
    body = {"type": "about:blank", "title": title, "status": status, "detail": detail}
    return Response(
        json.dumps(body), status, headers=headers, media_type="application/problem+json"
    )


# Defined after every helper it calls: serve.ingress pickles the app (and so these route
# functions with the module globals they see) when the class below is decorated.
# /docs and /openapi.json are the replicas' (forwarded like any request), not the gateway's.
gateway_app = FastAPI(title="LLMI3D on Ray Serve", docs_url=None, redoc_url=None, openapi_url=None)


@serve.deployment(ray_actor_options={"num_cpus": 0}, max_ongoing_requests=10_000)
@serve.ingress(gateway_app)
class LLMI3DGateway:
    """Forwards HTTP and WebSocket traffic to the model replicas (no model here)."""

    def __init__(self, replicas: DeploymentHandle, max_body_bytes: int, retries: int) -> None:
        self.replicas = replicas
        self.max_body_bytes = max_body_bytes
        self.retries = retries
        self.inbox = ChatInbox.remote()

    @gateway_app.websocket("/chat")
    async def chat(self, websocket: WebSocket) -> None:
        session = uuid.uuid4().hex
        inbox = self.inbox
        stream = self.replicas.options(stream=True).chat.remote(
            _portable(websocket.scope), inbox, session
        )

        async def client_to_replica() -> None:
            while True:  # websocket.connect first, as the app expects
                message = await websocket.receive()
                await inbox.put.remote(session, message)
                if message["type"] == "websocket.disconnect":
                    return

        pump = asyncio.create_task(client_to_replica())
        try:
            async for message in stream:
                await websocket.send(message)
                if message["type"] == "websocket.close":
                    break
        except REPLICA_LOST:
            logger.warning("chat session %s lost its replica", session)
            with contextlib.suppress(Exception):
                await websocket.close(1011, "replica lost; reconnect")
        finally:
            pump.cancel()
            await inbox.close.remote(session)

    @gateway_app.api_route("/{path:path}", methods=HTTP_METHODS, include_in_schema=False)
    async def forward(self, request: Request) -> Response:
        body = bytearray()
        async for chunk in request.stream():
            body += chunk
            if len(body) > self.max_body_bytes:
                return _problem(413, "request body too large", {})
        scope = _portable(request.scope)
        start, chunks, stream, attempts = await open_response(
            lambda: self.replicas.options(stream=True).http.remote(scope, bytes(body)),
            self.retries,
        )
        if start is None:
            return _problem(503, "no replica could take the request", {"Retry-After": "1"})
        response: Response = (
            Response(b"".join(chunks), status_code=start["status"])
            if stream is None
            else StreamingResponse(_body(stream), status_code=start["status"])
        )
        # Ray's proxy sets its own x-request-id (the same id: the replica's app echoes it).
        response.raw_headers = [(k, v) for k, v in start["headers"] if k != b"x-request-id"]
        if attempts > 1:
            response.raw_headers.append((ATTEMPTS_HEADER.encode(), str(attempts).encode()))
        return response


# ---- running it ------------------------------------------------------------------------------


def build_app(settings: Settings, options: RayOptions) -> Any:
    """The Serve application: the gateway bound to ``options.replicas`` model replicas."""
    replicas = LLMI3DReplica.options(**options.deployment_options(settings)).bind(
        settings.model_dump(mode="json")
    )
    return LLMI3DGateway.bind(replicas, settings.max_body_bytes, options.gateway_retries)


def start(settings: Settings, options: RayOptions) -> DeploymentHandle:
    """Connect to (or start) Ray, start Serve's proxy on ``host:port`` and deploy."""
    if not ray.is_initialized():
        ray.init(address=options.address, include_dashboard=False)
    logger.info("Ray cluster at %s", ray.get_runtime_context().gcs_address)
    serve.start(http_options={"host": settings.host, "port": settings.port})
    return serve.run(build_app(settings, options), name=APP_NAME, route_prefix="/")


def stop() -> None:
    """Delete the application (Ray drains its replicas), stop Serve, disconnect."""
    with contextlib.suppress(Exception):
        serve.delete(APP_NAME)
    serve.shutdown()
    ray.shutdown()


def serve_on_ray(settings: Settings, options: RayOptions) -> int:
    """``llmi3d serve --ray``: deploy, serve until SIGTERM / Ctrl-C, then drain and exit 0."""
    start(settings, options)
    stopping = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):  # after ray.init, which installs its own
        signal.signal(signum, lambda signum, frame: stopping.set())
    scaling = (
        f"{options.replicas}..{options.max_replicas} replicas"
        if options.max_replicas > options.replicas
        else f"{options.replicas} replicas"
    )
    logger.info(
        "Ray Serve: %s of %r on http://%s:%d", scaling, settings.model, settings.host, settings.port
    )
    stopping.wait()
    logger.info("stopping: draining the replicas")
    stop()
    return 0


def replica_actor(replica: str) -> Any:
    """The Ray actor of the replica named ``replica`` (an ``x-llmi3d-replica`` value)."""
    return ray.get_actor(f"SERVE_REPLICA::{APP_NAME}#LLMI3DReplica#{replica}", namespace="serve")


__all__ = ["REPLICA_HEADER", "RayOptions", "build_app", "serve_on_ray", "start", "stop"]
