"""Wire models of the OpenAI-compatible ``POST /v1/chat/completions`` (DESIGN section 5).

Pydantic only, like ``service/protocol.py``. The request is OpenAI's chat-completions shape: the
last user message carries the question or caption as ``text`` parts and the image as an
``image_url`` part with a data URL. What OpenAI has no field for travels in the ``llmi3d``
extension object (``extra_body={"llmi3d": {...}}`` with the ``openai`` client): the camera
(missing: the default 60 deg FOV), the task, a box or point prompt, the corners to include.
Unknown OpenAI parameters (``temperature``, ``top_p``, ...) are accepted and ignored: decoding
is greedy.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.protocol import Camera, Finite, GroundResponse, IncludeField


class TextPart(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["text"]
    text: str


class ImageURL(BaseModel):
    model_config = ConfigDict(extra="ignore")  # "detail" is OpenAI's, meaningless here
    url: str = Field(min_length=1)


class ImagePart(BaseModel):
    model_config = ConfigDict(extra="forbid")
    type: Literal["image_url"]
    image_url: ImageURL


class Message(BaseModel):
    model_config = ConfigDict(extra="ignore")  # name, tool_calls, ...
    role: Literal["system", "developer", "user", "assistant", "tool"]
    content: str | list[TextPart | ImagePart] | None = None

    def texts(self) -> list[str]:
        if self.content is None:
            return []
        if isinstance(self.content, str):
            return [self.content]
        return [part.text for part in self.content if isinstance(part, TextPart)]

    def images(self) -> list[str]:
        if not isinstance(self.content, list):
            return []
        return [part.image_url.url for part in self.content if isinstance(part, ImagePart)]


class Extension(BaseModel):
    """The ``llmi3d`` extension field of a request."""

    model_config = ConfigDict(extra="forbid")
    camera: Camera | None = None  # None: 60 deg horizontal FOV, centred principal point
    task: Literal["ground", "vqa"] = "vqa"  # vqa: an answer, then its box
    box_2d: tuple[Finite, Finite, Finite, Finite] | None = None
    point_2d: tuple[Finite, Finite] | None = None
    include: list[IncludeField] = Field(default_factory=list, max_length=2)


class ChatCompletionRequest(BaseModel):
    model_config = ConfigDict(extra="allow")
    model: str | None = None
    messages: list[Message] = Field(min_length=1, max_length=64)
    stream: bool = False
    llmi3d: Extension = Field(default_factory=Extension)


class AssistantMessage(BaseModel):
    role: Literal["assistant"] = "assistant"
    content: str


class Choice(BaseModel):
    index: int = 0
    message: AssistantMessage
    finish_reason: Literal["stop", "length"] = "stop"


class Usage(BaseModel):
    prompt_tokens: int
    completion_tokens: int
    total_tokens: int


class ChatCompletion(BaseModel):
    id: str
    object: Literal["chat.completion"] = "chat.completion"
    created: int
    model: str
    choices: list[Choice]
    usage: Usage
    llmi3d: GroundResponse  # the extension: the same body as POST /ground


class Delta(BaseModel):
    role: Literal["assistant"] | None = None
    content: str | None = None


class ChunkChoice(BaseModel):
    index: int = 0
    delta: Delta
    finish_reason: Literal["stop", "length"] | None = None


class ChatCompletionChunk(BaseModel):
    id: str
    object: Literal["chat.completion.chunk"] = "chat.completion.chunk"
    created: int
    model: str
    choices: list[ChunkChoice]
    llmi3d: GroundResponse | None = None  # on the last chunk


class ModelCard(BaseModel):
    id: str
    object: Literal["model"] = "model"
    created: int = 0
    owned_by: str = "llmi3d"


class ModelList(BaseModel):
    object: Literal["list"] = "list"
    data: list[ModelCard]


def openai_error(status: int, message: str, param: str | None = None) -> dict[str, Any]:
    """OpenAI's error body: ``{"error": {message, type, param, code}}``."""
    kind = {
        400: "invalid_request_error",
        401: "authentication_error",
        404: "not_found_error",
        413: "invalid_request_error",
        415: "invalid_request_error",
        422: "invalid_request_error",
        429: "rate_limit_error",
        503: "server_overloaded",
        504: "timeout",
    }.get(status, "server_error" if status >= 500 else "invalid_request_error")
    return {"error": {"message": message, "type": kind, "param": param, "code": str(status)}}


def assistant_content(response: GroundResponse) -> str:
    """The assistant message: the answer (VQA), then the grounded boxes as a JSON object."""
    boxes = {"detections": [d.model_dump(mode="json") for d in response.detections]}
    json_text = GroundBoxes.model_validate(boxes).model_dump_json()
    return f"{response.answer}\n{json_text}" if response.answer else json_text


class GroundBoxes(BaseModel):
    """The JSON object in the assistant message."""

    detections: list[dict[str, Any]]


def answer_text(content: str) -> str:
    """An assistant message without the boxes' JSON that ``assistant_content`` appends."""
    head, _, tail = content.rpartition("\n")
    if tail.startswith('{"detections"'):
        return head.strip()
    return content.strip()


def conversation(messages: list[Message]) -> list[tuple[str, str | None]]:
    """``(user text, assistant answer or None)`` turns, in order: consecutive user messages
    join, an assistant message closes the turn (its boxes' JSON dropped), system / developer /
    tool messages are skipped."""
    turns: list[tuple[str, str | None]] = []
    for message in messages:
        text = "\n".join(t for t in message.texts() if t.strip()).strip()
        if message.role == "user":
            if turns and turns[-1][1] is None:  # another part of the same question
                turns[-1] = (f"{turns[-1][0]}\n{text}".strip(), None)
            else:
                turns.append((text, None))
        elif message.role == "assistant" and turns and turns[-1][1] is None:
            turns[-1] = (turns[-1][0], answer_text(text))
    return turns
