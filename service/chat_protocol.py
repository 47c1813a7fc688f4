"""Frames of the WebSocket ``/chat`` (DESIGN section 5): the models the server and the SDK share.

Every frame is a JSON text ``{"type": ..., "request_id": ..., ...}``.

Client -> server:

- ``session.update`` ``{image?, camera?}``: the image (data URL, as in ``POST /ground``) and its
  intrinsics; a new image starts a new conversation (history cleared).
- ``chat.message`` ``{text, box_2d?, point_2d?, include?}``: a question about the session's
  image. The answer streams as ``response.text.delta`` frames, then ``response.detection`` (the
  3D box the 3D Query decodes after ``<pos>``, DESIGN section 2.2) and ``response.done``.
- ``ground.request``: the body of ``POST /ground``; ``image`` may be left out to use the
  session's image (and then ``camera`` defaults to the session's). Answered with one
  ``response.detection`` per box and ``response.done``, through the worker's batched path.
- ``request.cancel`` ``{request_id}``: stops that request; it ends with ``response.done``
  ``{"status": "cancelled"}``.
- ``ping`` -> ``pong``.

Server -> client: ``session.created`` (on connect), ``session.updated`` ``{image, camera}``,
``response.text.delta`` ``{delta}``, ``response.detection`` ``{detection}`` (the ``Detection``
of ``/ground``), ``response.done`` ``{status, answer, usage: {tokens, ttft_ms}}`` (a chat
answer) or ``{status, answer, batch_size, timing_ms}`` (a ground.request), ``error``
``{error: problem}`` with the RFC 9457 body of ``/ground``'s errors ``{type, title, status,
detail, request_id}`` (the session stays open), ``pong``.

Like ``service/protocol.py`` this module imports neither torch, FastAPI nor ``model``: the SDK's
``clients/chat.py`` builds its frames from these models (``ClientFrame.unchecked(...).wire()``:
the server is the one that validates them) and the server writes its own with
``ServerFrame.wire_text()``.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal, Self

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    model_serializer,
)

from service.protocol import (
    Camera,
    CameraOut,
    Detection,
    GroundParams,
    ImageInfo,
    IncludeField,
    Prompt,
)

REQUEST_ID_PATTERN = r"[A-Za-z0-9._:\-]{1,128}"
RequestId = Annotated[str, Field(pattern=f"^{REQUEST_ID_PATTERN}$")]


# ---- client frames -------------------------------------------------------------------------


class ClientFrame(BaseModel):
    """A frame a client sends; the server validates it with ``model_validate``."""

    model_config = ConfigDict(extra="forbid")
    type: str  # each frame's Literal
    request_id: RequestId | None = None

    @classmethod
    def unchecked(cls, **fields: Any) -> Self:
        """The frame as a client builds it, not validated: a bad value reaches the server,
        which answers with the ``error`` frame (and status) that names it."""
        return cls.model_construct(**fields)

    def wire(self) -> dict[str, Any]:
        """The frame's JSON object: its ``type`` and the fields that were given."""
        # warnings off: an unchecked frame may hold what the caller passed (a camera dict)
        data = self.model_dump(mode="json", exclude_unset=True, exclude={"type"}, warnings=False)
        return {"type": self.type, **data}


class SessionUpdate(ClientFrame):
    type: Literal["session.update"] = "session.update"
    image: str | None = Field(None, min_length=1)
    camera: Camera | None = None


class ChatMessage(ClientFrame, Prompt):
    """A question (``text``) with an optional box or point prompt, in image pixels."""

    type: Literal["chat.message"] = "chat.message"
    include: list[IncludeField] = Field(default_factory=list, max_length=2)


class GroundFrame(ClientFrame, GroundParams):
    type: Literal["ground.request"] = "ground.request"
    image: str | None = Field(None, min_length=1)


class RequestCancel(ClientFrame):
    type: Literal["request.cancel"] = "request.cancel"
    request_id: RequestId  # the request to stop


class Ping(ClientFrame):
    type: Literal["ping"] = "ping"


CLIENT_FRAMES: dict[str, type[ClientFrame]] = {
    "session.update": SessionUpdate,
    "chat.message": ChatMessage,
    "ground.request": GroundFrame,
    "request.cancel": RequestCancel,
    "ping": Ping,
}


# ---- server frames -------------------------------------------------------------------------


class ServerFrame(BaseModel):
    """A frame the server sends."""

    def wire_text(self) -> str:
        """The frame as the text the socket carries: compact JSON; a NaN or infinity raises
        ``ValueError`` (python-mode dump: the JSON mode would write it as null)."""
        return json.dumps(self.model_dump(), separators=(",", ":"), allow_nan=False)


class SessionLimits(BaseModel):
    max_message_bytes: int  # a longer frame closes the session with 1009
    idle_timeout_s: float  # no request frame and no running answer for this long: 1000
    max_new_tokens: int  # of one answer
    max_prompt_chars: int  # of one question or caption
    max_history_turns: int  # earlier (question, answer) pairs the session keeps


class SessionInfo(BaseModel):
    id: str
    model: str
    limits: SessionLimits


class SessionCreatedFrame(ServerFrame):
    type: Literal["session.created"] = "session.created"
    session: SessionInfo


class SessionUpdatedFrame(ServerFrame):
    type: Literal["session.updated"] = "session.updated"
    request_id: str | None
    image: ImageInfo
    camera: CameraOut


class TextDeltaFrame(ServerFrame):
    type: Literal["response.text.delta"] = "response.text.delta"
    request_id: str
    delta: str


class DetectionFrame(ServerFrame):
    type: Literal["response.detection"] = "response.detection"
    request_id: str
    detection: Detection


class Usage(BaseModel):
    tokens: int  # decoding steps of the answer
    ttft_ms: float | None  # submit to the first token; None when none was decoded


class DoneTiming(BaseModel):
    queue: float
    model: float
    total: float


class DoneFrame(ServerFrame):
    """The end of a request: a chat answer carries ``usage``, a ground.request ``batch_size``
    and ``timing_ms``; a cancelled ground.request neither."""

    type: Literal["response.done"] = "response.done"
    request_id: str
    status: Literal["completed", "cancelled"]
    answer: str | None
    usage: Usage | None = None
    batch_size: int | None = None
    timing_ms: DoneTiming | None = None

    @model_serializer(mode="wrap")
    def _drop_absent(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data = handler(self)
        for key in ("usage", "batch_size", "timing_ms"):
            if data.get(key) is None:
                data.pop(key, None)
        return data


class ErrorFrame(ServerFrame):
    type: Literal["error"] = "error"
    request_id: str | None  # None: the refused frame carried no usable id
    error: dict[str, Any]  # the problem+json body (service.errors.problem_json)


class PongFrame(ServerFrame):
    type: Literal["pong"] = "pong"
    request_id: str | None


__all__ = [
    "CLIENT_FRAMES",
    "REQUEST_ID_PATTERN",
    "ChatMessage",
    "ClientFrame",
    "DetectionFrame",
    "DoneFrame",
    "DoneTiming",
    "ErrorFrame",
    "GroundFrame",
    "Ping",
    "PongFrame",
    "RequestCancel",
    "RequestId",
    "ServerFrame",
    "SessionCreatedFrame",
    "SessionInfo",
    "SessionLimits",
    "SessionUpdate",
    "SessionUpdatedFrame",
    "TextDeltaFrame",
    "Usage",
]
