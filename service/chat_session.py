"""One WebSocket ``/chat`` session and the hub of an app's sessions (DESIGN section 5).

``ChatSession`` owns a socket's image (and its pixel lease), camera, history and running
requests: it reads the client's frames (``service/chat_protocol.py``), asks the
``GroundingService`` for every answer (a chat turn streams from the chat engine, a
``ground.request`` goes through the worker's batched path, every box through the service's one
box-to-JSON conversion) and writes the server's frames. ``ChatHub`` is what all sessions of one
app share; the route (``service/routes/chat.py``) only admits a socket and hands it over.

Close codes: 1000 idle timeout (``chat_idle_timeout_s`` / ``LLMI3D_CHAT_IDLE_TIMEOUT_S`` with no
request frame and no running answer; pings do not count, and the session's image goes back to
the pixel budget), 1001 server shutting down, 1008 missing/invalid API key, 1009
frame over ``ws_max_message_bytes``, 1011 internal error, 1013 overloaded or model not ready.

Decoding runs in ``service.chat_engine.ChatEngine`` (continuous batching across sessions) on the
inference worker thread; image decoding and ``Grounder.prepare`` run in the thread pool.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import re
import uuid
from collections import deque
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from fastapi import FastAPI, WebSocket
from pydantic import ValidationError
from starlette.websockets import WebSocketDisconnect, WebSocketState

from service.chat_engine import ChatMetrics, GenerationError, GenerationStream
from service.chat_protocol import (
    CLIENT_FRAMES,
    REQUEST_ID_PATTERN,
    ChatMessage,
    ClientFrame,
    DetectionFrame,
    DoneFrame,
    DoneTiming,
    ErrorFrame,
    GroundFrame,
    Ping,
    PongFrame,
    RequestCancel,
    ServerFrame,
    SessionCreatedFrame,
    SessionInfo,
    SessionLimits,
    SessionUpdate,
    SessionUpdatedFrame,
    TextDeltaFrame,
    Usage,
)
from service.clock import first_of
from service.errors import ProblemError, from_validation_error, problem_json
from service.grounding import GroundingService, SessionImage
from service.protocol import Camera, GroundParams, ImageInfo, Prompt
from service.settings import Settings

if TYPE_CHECKING:
    from model.network.inputs import PreparedInput
    from model.pipeline.grounder import Grounder
    from model.pipeline.prediction import Box3DPrediction

logger = logging.getLogger(__name__)

MAX_HISTORY_TURNS = 16  # earlier (question, answer) pairs kept; the context bounds them further
MAX_GROUND_IN_FLIGHT = 4  # ground.request frames one session may have running at once
STOP_TIMEOUT_S = 5.0  # closing: how long a cancelled request may take to send its last frame
CLOSE_NORMAL, CLOSE_GOING_AWAY, CLOSE_POLICY = 1000, 1001, 1008
CLOSE_TOO_BIG, CLOSE_INTERNAL, CLOSE_TRY_AGAIN = 1009, 1011, 1013

_SANE_REQUEST_ID = re.compile(REQUEST_ID_PATTERN)


# ---- per-app state -------------------------------------------------------------------------


class ChatHub:
    """What all sessions of one app share: the grounding service and its engine, the sessions."""

    def __init__(self, app: FastAPI) -> None:
        state = app.state
        self.settings: Settings = state.settings
        self.service: GroundingService = state.grounding
        self.grounder: Grounder = self.service.grounder
        self.engine = self.service.engine
        self.clock = self.service.clock  # idle timeouts (tests move it by hand)
        self.metrics = self.engine.metrics or ChatMetrics()
        self.sessions: set[ChatSession] = set()
        self.closing = False
        # The loop the sessions live on: another thread (a signal handler) closes them with
        # asyncio.run_coroutine_threadsafe(hub.close_all(), hub.loop).
        self.loop = asyncio.get_running_loop()

    async def drain(self, timeout: float) -> None:
        """Shutdown: no new questions; running answers finish (``response.done``) within
        ``timeout`` s, then every session closes with 1001."""
        self.closing = True
        tasks = [
            item.task
            for session in list(self.sessions)
            for item in session.running.values()
            if item.kind == "chat"
        ]
        if tasks:
            await asyncio.wait(tasks, timeout=timeout)
        await self.close_all()

    async def close_all(
        self, code: int = CLOSE_GOING_AWAY, reason: str = "server shutdown"
    ) -> None:
        """Stop every session's requests and close it (the app's shutdown hook)."""
        self.closing = True
        await asyncio.gather(
            *(session.close(code, reason) for session in list(self.sessions)),
            return_exceptions=True,
        )


# ---- one session ---------------------------------------------------------------------------


@dataclass
class _Running:
    kind: Literal["chat", "ground"]
    task: asyncio.Task[None]
    cancelled: bool = False


class FrameError(Exception):
    """A client frame was refused: answered with an ``error`` frame, the session goes on."""

    def __init__(self, problem: ProblemError, request_id: str | None) -> None:
        super().__init__(problem.detail)
        self.problem = problem
        self.request_id = request_id


class ChatSession:
    """One WebSocket: its image, camera, history and running requests."""

    def __init__(self, websocket: WebSocket, hub: ChatHub) -> None:
        self.ws = websocket
        self.hub = hub
        self.settings = hub.settings
        self.id = uuid.uuid4().hex
        self.service = hub.service
        self.image: SessionImage | None = None  # holds a pixel lease while kept
        self.history: deque[tuple[str, str]] = deque(maxlen=MAX_HISTORY_TURNS)
        self.running: dict[str, _Running] = {}
        # the idle timeout counts from the last frame that asked for work (not a ping) or the
        # end of the last answer: pings alone cannot hold the session and its image forever
        self.clock = hub.clock
        self.last_work = self.clock()
        self._send_lock = asyncio.Lock()
        self._closed = False

    # ---- transport ----

    async def send(self, frame: ServerFrame) -> None:
        text = frame.wire_text()
        async with self._send_lock:
            if self._closed or self.ws.application_state != WebSocketState.CONNECTED:
                return
            try:
                await self.ws.send_text(text)
            except (WebSocketDisconnect, RuntimeError, OSError):
                self._closed = True  # the client went away; the receive loop ends the session

    async def send_error(self, problem: ProblemError, request_id: str | None) -> None:
        body = problem_json(
            problem.status, problem.title, problem.detail, request_id or "", problem.errors
        )  # request_id "" : the frame carried no usable one
        await self.send(ErrorFrame(request_id=request_id, error=body))

    async def close(self, code: int, reason: str) -> None:
        await self.stop_requests()
        async with self._send_lock:
            if self._closed:
                return
            self._closed = True
            with contextlib.suppress(WebSocketDisconnect, RuntimeError, OSError):
                await self.ws.close(code, reason)

    def key(self, request_id: str) -> tuple[str, str]:
        """The engine's key: a client's request id is scoped to its session (DESIGN 5)."""
        return (self.id, request_id)

    def forget_image(self) -> None:
        if self.image is not None:
            self.image.release()
            self.image = None

    async def stop_requests(self) -> None:
        """Cancel what is running; a chat answer still gets its ``response.done`` cancelled."""
        running = list(self.running.items())
        for request_id, item in running:
            item.cancelled = True
            if item.kind == "chat":
                self.hub.engine.cancel(self.key(request_id))  # it ends and sends its done frame
            else:
                item.task.cancel()
        tasks = [item.task for _, item in running]
        if tasks:
            _, late = await asyncio.wait(tasks, timeout=STOP_TIMEOUT_S)
            for task in late:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    # ---- the receive loop ----

    async def run(self) -> None:
        settings = self.settings
        limits = SessionLimits(
            max_message_bytes=settings.ws_max_message_bytes,
            idle_timeout_s=settings.chat_idle_timeout_s,
            max_new_tokens=self.hub.engine.max_new_tokens,
            max_prompt_chars=self.ws.app.state.max_prompt_chars,
            max_history_turns=MAX_HISTORY_TURNS,
        )
        model = self.hub.grounder.name
        await self.send(
            SessionCreatedFrame(session=SessionInfo(id=self.id, model=model, limits=limits))
        )
        try:
            while not self._closed:
                message = await self._receive()
                if message is None:
                    return
                await self._on_message(message)
        except WebSocketDisconnect:
            return
        except Exception:
            logger.exception("chat session %s failed", self.id)
            await self.close(CLOSE_INTERNAL, "internal error")

    async def _receive(self) -> dict[str, Any] | None:
        """The next client message, or None once the session is over (idle, closed, gone)."""
        receive = asyncio.ensure_future(self.ws.receive())
        idle_s = self.settings.chat_idle_timeout_s
        try:
            while not await first_of(receive, self.clock, self.last_work + idle_s):
                if self.running:  # a streaming answer is activity too
                    self.last_work = self.clock()
                    continue
                receive.cancel()
                await self.close(CLOSE_NORMAL, f"idle timeout: no request for {idle_s:g} s")
                return None
        finally:
            if not receive.done():
                receive.cancel()
        message = receive.result()
        if message["type"] == "websocket.disconnect":
            return None
        return message

    async def _on_message(self, message: dict[str, Any]) -> None:
        text, data = message.get("text"), message.get("bytes")
        size = len(text.encode("utf-8")) if text is not None else len(data or b"")
        if size > self.settings.ws_max_message_bytes:
            limit = self.settings.ws_max_message_bytes
            await self.close(CLOSE_TOO_BIG, f"frame of {size} bytes is over the limit of {limit}")
            return
        try:
            if text is None:
                raise FrameError(
                    ProblemError(400, detail="send JSON text frames, not binary"), None
                )
            frame = self._parse(text)
            await self._dispatch(frame)
        except FrameError as exc:
            await self.send_error(exc.problem, exc.request_id)

    def _parse(self, text: str) -> ClientFrame:
        try:
            raw = json.loads(text)
        except (json.JSONDecodeError, RecursionError) as exc:
            detail = f"the frame is not valid JSON: {exc}"[:200]
            raise FrameError(ProblemError(400, detail=detail), None) from None
        if not isinstance(raw, dict):
            raise FrameError(ProblemError(400, detail="a frame must be a JSON object"), None)
        request_id = raw.get("request_id")
        if not (isinstance(request_id, str) and _SANE_REQUEST_ID.fullmatch(request_id)):
            request_id = None  # echo only a well-formed id back
        kind = raw.get("type")
        model = CLIENT_FRAMES.get(kind) if isinstance(kind, str) else None
        if model is None:
            known = ", ".join(CLIENT_FRAMES)
            detail = f"unknown frame type {str(kind)[:64]!r}; known: {known}"
            raise FrameError(ProblemError(400, detail=detail), request_id)
        try:
            return model.model_validate(raw)
        except ValidationError as exc:
            raise FrameError(from_validation_error(exc, ("frame",)), request_id) from None

    async def _dispatch(self, frame: ClientFrame) -> None:
        if isinstance(frame, Ping):  # answered, but not work: it does not reset the idle timer
            await self.send(PongFrame(request_id=frame.request_id))
            return
        self.last_work = self.clock()
        if isinstance(frame, SessionUpdate):
            await self._update(frame)
        elif isinstance(frame, RequestCancel):
            await self._cancel(frame.request_id)
        elif isinstance(frame, ChatMessage):
            request_id = self._new_request_id(frame.request_id, "chat")
            if self.hub.closing:
                problem = ProblemError(503, detail="the server is shutting down")
                raise FrameError(problem, request_id)
            if self.service.structured_vqa:  # answered from the 3D boxes, as over /ground
                self._check_chat(frame, request_id)
                self._spawn("chat", request_id, self._answer(frame, request_id))
                return
            prepared = await self._prepare_chat(frame, request_id)
            # Submitted here, not in the task: a request.cancel read next always finds it.
            stream = self.hub.engine.submit(prepared, self.key(request_id))
            self._spawn("chat", request_id, self._stream_answer(frame, stream, request_id))
        elif isinstance(frame, GroundFrame):
            request_id = self._new_request_id(frame.request_id, "ground")
            self._spawn("ground", request_id, self._ground(frame, request_id))

    # ---- session.update ----

    async def _update(self, frame: SessionUpdate) -> None:
        rid = frame.request_id
        if frame.image is None and self.image is None:
            problem = ProblemError(400, detail="the session has no image yet: send one")
            raise FrameError(problem, rid)
        image = await self._resolve_image(frame.image, frame.camera, rid)
        if frame.image is not None:
            self.history.clear()  # a new picture is a new conversation
            self.forget_image()  # its lease goes back to the budget
        self.image = image
        width, height, camera = image.width, image.height, image.camera
        image_info = ImageInfo(width=width, height=height)
        await self.send(SessionUpdatedFrame(request_id=rid, image=image_info, camera=camera))

    # ---- chat.message ----

    def _check_chat(self, frame: ChatMessage, request_id: str) -> SessionImage:
        """The session's image for a chat.message: 409 while an answer streams, 400 with no
        image yet, 413 for a question over the limit."""
        if any(running.kind == "chat" for running in self.running.values()):
            problem = ProblemError(
                409, detail="an answer is still streaming: wait for it or cancel it first"
            )
            raise FrameError(problem, request_id)
        if self.image is None:
            problem = ProblemError(
                400, detail="send session.update with an image before chat.message"
            )
            raise FrameError(problem, request_id)
        try:
            self.service.check_text(frame.text)
        except ProblemError as problem:
            raise FrameError(problem, request_id) from None
        return self.image

    async def _answer(self, frame: ChatMessage, rid: str) -> None:
        """A structured answer (``GroundingService.ground`` task "vqa" with this session's
        history, as /ground and /v1/chat/completions): its text, its boxes, done."""
        image, started = self.image, self.clock()
        assert image is not None  # _check_chat
        prompt = Prompt(text=frame.text, box_2d=frame.box_2d, point_2d=frame.point_2d)
        params = GroundParams(prompt=prompt, task="vqa", include=frame.include)
        running = self.running[rid]

        async def on_text(delta: str) -> None:
            await self.send(TextDeltaFrame(request_id=rid, delta=delta))

        try:
            response = await self.service.ground(
                params,
                image,
                started=started,
                is_cancelled=lambda: running.cancelled,
                request_id=rid,
                on_text=on_text,
                history=tuple(self.history),
            )
        except ProblemError as problem:
            await self.send_error(problem, rid)
            return
        for detection in response.detections:
            await self.send(DetectionFrame(request_id=rid, detection=detection))
        answer, timing = response.answer or "", response.timing_ms
        self.history.append((frame.text, answer))
        await self.send(
            DoneFrame(
                request_id=rid,
                status="completed",
                answer=answer,
                usage=Usage(tokens=0, ttft_ms=None),  # written from the boxes, not decoded
                batch_size=response.batch_size,
                timing_ms=DoneTiming(
                    queue=round(timing.queue, 3),
                    model=round(timing.model, 3),
                    total=round(timing.total, 3),
                ),
            )
        )

    async def _prepare_chat(self, frame: ChatMessage, request_id: str) -> PreparedInput:
        if any(running.kind == "chat" for running in self.running.values()):
            problem = ProblemError(
                409, detail="an answer is still streaming: wait for it or cancel it first"
            )
            raise FrameError(problem, request_id)
        image = self.image
        if image is None:
            problem = ProblemError(
                400, detail="send session.update with an image before chat.message"
            )
            raise FrameError(problem, request_id)
        try:
            self.service.check_text(frame.text)
            history = self._fitting_history(frame.text)
            return await self.service.prepare_turn(image, frame, history)
        except ProblemError as problem:
            raise FrameError(problem, request_id) from None

    def _fitting_history(self, text: str) -> list[tuple[str, str]]:
        """The latest turns whose tokens fit the model's prompt budget with this question."""
        config, tokenizer = self.hub.grounder.config, self.hub.grounder.tokenizer
        room = config.prompt_budget - len(tokenizer.encode(text))
        kept: list[tuple[str, str]] = []
        for question, answer in reversed(self.history):
            room -= len(tokenizer.encode(f"USER: {question}\nASSISTANT: {answer}\n"))
            if room < 0:
                break
            kept.append((question, answer))
        return kept[::-1]

    async def _stream_answer(self, frame: ChatMessage, stream: GenerationStream, rid: str) -> None:
        assert self.image is not None
        image, include = self.image, set(frame.include)
        pieces: list[str] = []
        status, answer = "cancelled", None
        try:
            async for event in stream:
                if event.text_delta:
                    pieces.append(event.text_delta)
                    await self.send(TextDeltaFrame(request_id=rid, delta=event.text_delta))
                if event.detection is not None:
                    await self._send_detection(event.detection, image, include, rid)
                if event.done:
                    status, answer = "completed", event.answer or "".join(pieces)
        except GenerationError as exc:
            await self.send_error(ProblemError(500, detail=str(exc)), rid)
            return
        finally:
            if status != "completed":
                self.hub.engine.cancel(self.key(rid))  # task cancelled (closing): free the slot
        if answer is not None:
            self.history.append((frame.text, answer))
        ttft = stream.ttft_s
        usage = Usage(tokens=stream.tokens, ttft_ms=None if ttft is None else round(1000 * ttft, 3))
        await self.send(
            DoneFrame(
                request_id=rid,
                status=status,
                answer=answer if answer is not None else "".join(pieces),
                usage=usage,
            )
        )

    async def _send_detection(
        self, prediction: Box3DPrediction, image: SessionImage, include: set[str], rid: str
    ) -> None:
        try:
            detection = self.service.detection(prediction, image, include)
        except ProblemError as problem:
            await self.send_error(problem, rid)
            return
        await self.send(DetectionFrame(request_id=rid, detection=detection))

    # ---- ground.request ----

    async def _ground(self, frame: GroundFrame, rid: str) -> None:
        started = self.clock()
        params = GroundParams(
            camera=frame.camera, prompt=frame.prompt, task=frame.task, include=frame.include
        )
        image: str | SessionImage
        if frame.image is not None:
            image = frame.image
        elif self.image is None:
            problem = ProblemError(
                400, detail="ground.request needs an image, or one set by session.update"
            )
            await self.send_error(problem, rid)
            return
        else:
            image = self.image
            if frame.camera is None:  # the session's camera for the session's image
                params = params.model_copy(update={"camera": self.image.camera_in})
        running = self.running[rid]
        try:
            response = await self.service.ground(
                params,
                image,
                started=started,
                is_cancelled=lambda: running.cancelled,
                request_id=rid,
            )
        except ProblemError as problem:
            await self.send_error(problem, rid)
            return
        for detection in response.detections:
            await self.send(DetectionFrame(request_id=rid, detection=detection))
        timing = response.timing_ms
        await self.send(
            DoneFrame(
                request_id=rid,
                status="completed",
                answer=response.answer,
                batch_size=response.batch_size,
                timing_ms=DoneTiming(
                    queue=round(timing.queue, 3),
                    model=round(timing.model, 3),
                    total=round(timing.total, 3),
                ),
            )
        )

    async def _resolve_image(
        self, image: str | None, camera: Camera | None, rid: str | None
    ) -> SessionImage:
        """Decode `image` (leased) or, with None, the session's pixels under `camera`."""
        try:
            if image is None:
                assert self.image is not None  # callers checked
                return await self.service.with_camera(self.image, camera)
            return await self.service.decode_image(image, camera)
        except ProblemError as problem:
            raise FrameError(problem, rid) from None

    # ---- requests ----

    def _new_request_id(self, presented: str | None, kind: str) -> str:
        request_id = presented or uuid.uuid4().hex
        if request_id in self.running:
            problem = ProblemError(409, detail=f"request_id {request_id!r} is already running")
            raise FrameError(problem, request_id)
        if kind == "ground":
            grounds = sum(1 for running in self.running.values() if running.kind == "ground")
            if grounds >= MAX_GROUND_IN_FLIGHT:
                detail = f"at most {MAX_GROUND_IN_FLIGHT} ground.request may run per session"
                raise FrameError(ProblemError(429, detail=detail), request_id)
        return request_id

    def _spawn(self, kind: Literal["chat", "ground"], request_id: str, work: Any) -> None:
        task = asyncio.create_task(self._guarded(work, request_id))
        self.running[request_id] = _Running(kind, task)
        task.add_done_callback(lambda _: self.running.pop(request_id, None))

    async def _guarded(self, work: Any, request_id: str) -> None:
        try:
            await work
        except asyncio.CancelledError:
            raise
        except Exception:
            logger.exception("chat request %s failed [session %s]", request_id, self.id)
            await self.send_error(ProblemError(500, detail="internal error"), request_id)
        finally:
            self.last_work = self.clock()

    async def _cancel(self, request_id: str) -> None:
        running = self.running.get(request_id)
        if running is None:
            problem = ProblemError(404, detail=f"no running request with id {request_id!r}")
            raise FrameError(problem, request_id)
        running.cancelled = True
        if running.kind == "chat" and not self.service.structured_vqa:
            self.hub.engine.cancel(self.key(request_id))  # it ends; it sends the done frame
            return
        running.task.cancel()  # ground (or a structured answer): the worker drops what has
        # not run yet
        with contextlib.suppress(asyncio.CancelledError):
            await running.task
        await self.send(DoneFrame(request_id=request_id, status="cancelled", answer=None))
