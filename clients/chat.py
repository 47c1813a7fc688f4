"""`ChatSession`: multi-turn VQA chat over the service's WebSocket ``/chat`` (DESIGN §5).

    async with ChatSession("http://127.0.0.1:8000", api_key="...") as chat:
        await chat.set_image("000007.png", {"fx": 721.5, "fy": 721.5, "cx": 609.6, "cy": 172.9})
        async for event in chat.ask("How far away is the car?"):
            if isinstance(event, TextDelta):
                print(event.text, end="", flush=True)
            elif isinstance(event, DetectionEvent):
                print(event.detection.depth)
        print(chat.history)  # [(question, answer), ...]

The session speaks the ``/chat`` frames of ``service/chat_protocol.py`` (the server's own
models): ``session.update`` (image as a data URL + camera), ``chat.message``,
``ground.request``, ``request.cancel``, ``ping``; it reads
``session.created``, ``session.updated``, ``response.text.delta``, ``response.detection``,
``response.done``, ``error`` and ``pong``. A background reader routes every server frame to
the request it answers (by ``request_id``), so `cancel()` may be called from anywhere.

Errors: an ``error`` frame raises the `ProblemError` subclass of its status (the session stays
open); the server closing the socket maps its close code (1008 → `Unauthorized`, 1013 →
`Overloaded`, 1009 → `PayloadTooLarge`, 1011 → `ServerError`); no connection at all is
`ConnectionFailed`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import websockets
from websockets.asyncio.client import ClientConnection, connect

from clients.errors import (
    ConnectionFailed,
    LLMI3DError,
    Overloaded,
    PayloadTooLarge,
    ProblemError,
    RequestTimeout,
    ServerError,
    Unauthorized,
    error_from_problem,
)
from clients.images import ColorOrder, encode_image
from clients.sdk import CameraLike, camera_payload
from service.chat_protocol import (
    ChatMessage,
    ClientFrame,
    GroundFrame,
    Ping,
    RequestCancel,
    SessionUpdate,
)
from service.protocol import CameraOut, Detection, Problem

logger = logging.getLogger(__name__)

# WebSocket close codes of DESIGN §5 → (error class, HTTP-like status for its problem).
_CLOSE_ERRORS: dict[int, tuple[type[ProblemError], int]] = {
    1008: (Unauthorized, 401),
    1009: (PayloadTooLarge, 413),
    1011: (ServerError, 500),
    1013: (Overloaded, 503),
    1001: (Overloaded, 503),  # going away: the server is shutting down
}


@dataclass(frozen=True)
class TextDelta:
    """A piece of the streamed answer."""

    text: str
    request_id: str


@dataclass(frozen=True)
class DetectionEvent:
    """The 3D box the model grounded for this answer (the same object as in ``/ground``)."""

    detection: Detection
    request_id: str


@dataclass(frozen=True)
class Done:
    """The end of a request: ``status`` is ``"completed"`` or ``"cancelled"``."""

    request_id: str
    status: str
    answer: str | None
    usage: dict[str, Any] = field(default_factory=dict)

    @property
    def cancelled(self) -> bool:
        return self.status == "cancelled"


ChatEvent = TextDelta | DetectionEvent | Done


def chat_url(url: str) -> str:
    """``ws(s)://host[:port]/chat`` from a server base URL (``http(s)://`` or ``ws(s)://``)."""
    parts = urlsplit(url)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None or not parts.netloc:
        raise ValueError(f"url must be http(s):// or ws(s)://host[:port], got {url!r}")
    path = parts.path.rstrip("/")
    if not path.endswith("/chat"):
        path += "/chat"
    return urlunsplit((scheme, parts.netloc, path, parts.query, ""))


def _closed_error(exc: websockets.ConnectionClosed) -> LLMI3DError:
    """The error for a closed socket, by the close code the server sent (1006: none)."""
    frame = exc.rcvd
    return _close_code_error(frame.code if frame else 1006, frame.reason if frame else "")


def _close_code_error(code: int, reason: str) -> LLMI3DError:
    cls, status = _CLOSE_ERRORS.get(code, (None, 0))
    if cls is None:
        return ConnectionFailed(
            f"the chat connection closed (code {code}{': ' + reason if reason else ''})"
        )
    problem = Problem(
        title=f"WebSocket closed ({code})", status=status, detail=reason, request_id=""
    )
    return cls(problem)


def _prompt_fields(
    text: str,
    box: tuple[float, float, float, float] | None,
    point: tuple[float, float] | None,
) -> dict[str, Any]:
    """A ``Prompt``'s fields as given: the text, and the box or point as floats."""
    fields: dict[str, Any] = {"text": text}
    if box is not None:
        fields["box_2d"] = [float(v) for v in box]
    if point is not None:
        fields["point_2d"] = [float(v) for v in point]
    return fields


_CLOSED = object()  # sentinel a request's queue gets when the connection ends


class ChatSession:
    """One ``/chat`` WebSocket session: its image, its history, its streaming answers."""

    def __init__(
        self,
        url: str,
        api_key: str | None = None,
        open_timeout: float = 10.0,
        frame_timeout: float = 120.0,
    ) -> None:
        self.url = chat_url(url)
        self.api_key = api_key
        self.open_timeout = open_timeout
        self.frame_timeout = frame_timeout  # longest wait for the next frame of a request
        self.history: list[tuple[str, str]] = []  # completed (question, answer) turns
        self.session: dict[str, Any] = {}  # the session.created body: id, model, limits
        self.camera: CameraOut | None = None  # the camera the server uses for the image
        self._ws: ClientConnection | None = None
        self._reader: asyncio.Task[None] | None = None
        self._queues: dict[str, asyncio.Queue[Any]] = {}
        self._closed_error: LLMI3DError | None = None
        self._active: str | None = None  # the chat.message whose answer is streaming

    # ------------------------------------------------------------------ connection

    async def __aenter__(self) -> ChatSession:
        await self.connect()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    async def connect(self) -> None:
        """Open the socket and wait for ``session.created``."""
        headers = {"Authorization": f"Bearer {self.api_key}"} if self.api_key else None
        try:
            self._ws = await connect(
                self.url,
                additional_headers=headers,
                open_timeout=self.open_timeout,
                max_size=2**22,
            )
        except TimeoutError as exc:
            raise RequestTimeout(f"no WebSocket handshake with {self.url} in time") from exc
        except (OSError, websockets.InvalidHandshake, websockets.InvalidURI) as exc:
            raise ConnectionFailed(f"could not open {self.url}: {exc}") from exc
        try:
            async with asyncio.timeout(self.open_timeout):
                first = json.loads(await self._ws.recv())
        except websockets.ConnectionClosed as exc:
            raise _closed_error(exc) from exc
        except TimeoutError as exc:
            await self._ws.close()
            raise RequestTimeout(f"{self.url} sent no session.created in time") from exc
        if first.get("type") != "session.created":
            await self._ws.close()
            raise LLMI3DError(f"expected session.created, got {first.get('type')!r}")
        self.session = first.get("session", {})
        self._reader = asyncio.create_task(self._read(), name="llmi3d-chat-reader")

    async def close(self) -> None:
        if self._ws is not None:
            await self._ws.close()
        if self._reader is not None:
            self._reader.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reader
        self._ws = self._reader = None

    async def _read(self) -> None:
        assert self._ws is not None
        try:
            async for message in self._ws:
                frame = json.loads(message)
                queue = self._queues.get(frame.get("request_id") or "")
                if queue is not None:
                    queue.put_nowait(frame)
                else:
                    logger.debug("chat frame for no waiting request: %s", frame.get("type"))
        except websockets.ConnectionClosed as exc:
            self._closed_error = _closed_error(exc)
        else:  # closed cleanly by either side
            code = self._ws.close_code
            reason = self._ws.close_reason or ""
            self._closed_error = _close_code_error(1006 if code is None else code, reason)
        for queue in self._queues.values():
            queue.put_nowait(_CLOSED)

    async def _send(self, frame: ClientFrame) -> None:
        if self._ws is None:
            raise LLMI3DError("the chat session is not connected (use `async with`)")
        if self._closed_error is not None:
            raise self._closed_error
        try:
            await self._ws.send(json.dumps(frame.wire()))
        except websockets.ConnectionClosed as exc:
            raise _closed_error(exc) from exc

    def _open_request(self) -> tuple[str, asyncio.Queue[Any]]:
        request_id = uuid.uuid4().hex
        queue: asyncio.Queue[Any] = asyncio.Queue()
        self._queues[request_id] = queue
        return request_id, queue

    async def _next(self, queue: asyncio.Queue[Any]) -> dict[str, Any]:
        """The next frame of a request; raises its error or the connection's end."""
        try:
            async with asyncio.timeout(self.frame_timeout):
                frame = await queue.get()
        except TimeoutError as exc:
            raise RequestTimeout(f"no frame from the server in {self.frame_timeout} s") from exc
        if frame is _CLOSED:
            assert self._closed_error is not None
            raise self._closed_error
        if frame.get("type") == "error":
            raise error_from_problem(frame.get("error", {}))
        return frame

    # ------------------------------------------------------------------ requests

    async def set_image(
        self,
        image: Any,
        camera: CameraLike = None,
        color_order: ColorOrder | None = None,
    ) -> CameraOut:
        """Send the image (path, bytes, array, PIL) and its camera; a new conversation starts.

        Returns the camera the server resolved (``source`` says whether it is the default).
        """
        encoded = encode_image(image, color_order)
        fields: dict[str, Any] = {"image": encoded.data_url()}
        if (camera_body := camera_payload(camera)) is not None:
            fields["camera"] = camera_body
        reply = await self._request(SessionUpdate, **fields)
        self.history.clear()  # the server starts a new conversation with a new image
        self.camera = CameraOut.model_validate(reply["camera"])
        return self.camera

    async def _request(self, kind: type[ClientFrame], **fields: Any) -> dict[str, Any]:
        """Send a ``kind`` frame with ``fields`` under a new request id; its one reply."""
        request_id, queue = self._open_request()
        try:
            await self._send(kind.unchecked(**fields, request_id=request_id))
            return await self._next(queue)
        finally:
            self._queues.pop(request_id, None)

    async def ask(
        self,
        text: str,
        box: tuple[float, float, float, float] | None = None,
        point: tuple[float, float] | None = None,
    ) -> AsyncIterator[ChatEvent]:
        """Ask about the image: yields `TextDelta`s, then a `DetectionEvent` (if the model
        grounded a box) and a final `Done`. A completed answer joins `history`."""
        if not isinstance(text, str) or not text.strip():
            raise ValueError(f"text must be a non-blank string, got {text!r}")
        if self._active is not None:  # an abandoned stream: end it before a new question
            await self._end_abandoned()
        prompt = _prompt_fields(text, box, point)
        request_id, queue = self._open_request()
        self._active = request_id
        finished = False
        try:
            await self._send(ChatMessage.unchecked(**prompt, request_id=request_id))
            while True:
                event = self._event(await self._next(queue), request_id)
                if event is None:
                    continue
                if isinstance(event, Done):
                    finished, self._active = True, None
                    if event.status == "completed" and event.answer is not None:
                        self.history.append((text, event.answer))
                    yield event
                    return
                yield event
        except LLMI3DError:  # an error frame (or the connection's end) ends the request
            finished, self._active = True, None
            raise
        finally:
            # A caller that stopped reading early leaves the request running: the next
            # ask() cancels it and drains its frames, so the queue stays until then.
            if finished:
                self._queues.pop(request_id, None)

    async def _end_abandoned(self) -> None:
        """Cancel the answer a caller stopped reading, and wait until the server ends it."""
        request_id, self._active = self._active, None
        assert request_id is not None
        queue = self._queues.get(request_id)
        try:
            with contextlib.suppress(ProblemError):  # 404: it had finished already
                await self._send(RequestCancel.unchecked(request_id=request_id))
                while queue is not None:
                    if (await self._next(queue)).get("type") == "response.done":
                        break
        finally:
            self._queues.pop(request_id, None)

    @staticmethod
    def _event(frame: dict[str, Any], request_id: str) -> ChatEvent | None:
        kind = frame.get("type")
        if kind == "response.text.delta":
            return TextDelta(frame.get("delta", ""), request_id)
        if kind == "response.detection":
            return DetectionEvent(Detection.model_validate(frame["detection"]), request_id)
        if kind == "response.done":
            return Done(
                request_id, frame.get("status", "completed"), frame.get("answer"),
                frame.get("usage") or {},
            )  # fmt: skip
        logger.debug("ignoring chat frame %r", kind)
        return None

    async def cancel(self) -> bool:
        """Stop the answer that is streaming; its `ask` ends with ``Done(status="cancelled")``.

        Returns False when nothing was streaming.
        """
        request_id = self._active
        if request_id is None:
            return False
        await self._send(RequestCancel.unchecked(request_id=request_id))
        return True

    async def ground(
        self,
        text: str,
        box: tuple[float, float, float, float] | None = None,
        point: tuple[float, float] | None = None,
        include: tuple[str, ...] = ("corners_2d", "corners_3d"),
    ) -> list[Detection]:
        """``ground.request`` on the session's image: the boxes, as ``POST /ground`` gives."""
        prompt = _prompt_fields(text, box, point)
        request_id, queue = self._open_request()
        detections: list[Detection] = []
        try:
            frame = GroundFrame.unchecked(
                request_id=request_id, prompt=prompt, include=list(include)
            )
            await self._send(frame)
            while True:
                event = self._event(await self._next(queue), request_id)
                if isinstance(event, DetectionEvent):
                    detections.append(event.detection)
                elif isinstance(event, Done):
                    return detections
        finally:
            self._queues.pop(request_id, None)

    async def ping(self) -> float:
        """Round trip of an application-level ``ping`` → ``pong``, in seconds."""
        loop = asyncio.get_running_loop()
        started = loop.time()
        reply = await self._request(Ping)
        if reply.get("type") != "pong":
            raise LLMI3DError(f"expected pong, got {reply.get('type')!r}")
        return loop.time() - started
