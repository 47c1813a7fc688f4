"""OpenAI-compatible ``POST /v1/chat/completions`` and ``GET /v1/models`` (DESIGN section 5).

A transport over ``service.grounding.GroundingService`` like ``/ground``: the same API keys
(``Authorization: Bearer``, which is what the ``openai`` client sends), the same limits, the same
batcher and chat engine. The last user message's text is the question (``llmi3d.task = "vqa"``,
the default) or the caption (``"ground"``); its ``image_url`` (a data URL) is the image, or the
latest image of an earlier user message; the earlier user / assistant turns are the
conversation's history (as a chat session's, oldest dropped first when the context is full;
system messages are accepted and not read: the model has no system prompt). The answer is
the assistant message: the answer text, then the grounded boxes as a JSON object; the full
``/ground`` response rides in the ``llmi3d`` extension field. ``stream: true`` sends
server-sent events: one chunk per decoded text delta, then the JSON, then a last chunk with
``finish_reason`` and ``llmi3d``, then ``data: [DONE]``. Errors are OpenAI's
``{"error": {message, type, param, code}}`` with the HTTP status /ground uses.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
import uuid
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import ValidationError

from service.auth import WWW_AUTHENTICATE, api_key_ok, presented_api_key
from service.errors import ProblemError, from_validation_error, request_id_of
from service.grounding import GroundingService, History
from service.openai_protocol import (
    AssistantMessage,
    ChatCompletion,
    ChatCompletionChunk,
    ChatCompletionRequest,
    Choice,
    ChunkChoice,
    Delta,
    ModelCard,
    ModelList,
    Usage,
    assistant_content,
    conversation,
    openai_error,
)
from service.protocol import GroundParams, GroundResponse, Prompt
from service.routes.ground import openapi_schemas, ready_worker, text_of

router = APIRouter(prefix="/v1", tags=["openai"])


def request_schemas() -> dict[str, Any]:
    """The hand-read request body's component schemas (merged into the app's OpenAPI)."""
    return openapi_schemas(ChatCompletionRequest)


def _error_response(problem: ProblemError, request_id: str) -> JSONResponse:
    headers = {k: v for k, v in problem.headers.items() if k.lower() in ("retry-after",)}
    if problem.status == 401:
        headers["WWW-Authenticate"] = WWW_AUTHENTICATE
    param = None
    if problem.errors:
        param = ".".join(str(p) for p in problem.errors[0]["loc"][1:]) or None
    body = openai_error(problem.status, problem.detail or problem.title, param)
    body["error"]["request_id"] = request_id
    return JSONResponse(body, status_code=problem.status, headers=headers)


def _check_key(request: Request) -> None:
    if not api_key_ok(presented_api_key(request), request.app.state.settings):
        raise ProblemError(401, detail="a valid API key is required (Authorization: Bearer)")


@router.get("/models", summary="The served model (OpenAI shape)", response_model=ModelList)
async def models(request: Request) -> Response:
    try:
        _check_key(request)
        ready_worker(request)
    except ProblemError as problem:
        return _error_response(problem, request_id_of(request.scope))
    name = request.app.state.grounding.name
    return Response(
        ModelList(data=[ModelCard(id=name)]).model_dump_json(), media_type="application/json"
    )


@router.post(
    "/chat/completions",
    summary="Chat completion with a grounded 3D box (OpenAI shape)",
    response_model=ChatCompletion,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": {"$ref": "#/components/schemas/ChatCompletionRequest"}
                }
            },
        }
    },
)
async def chat_completions(request: Request) -> Response:
    request_id = request_id_of(request.scope)
    try:
        _check_key(request)
        started = ready_worker(request).clock()
        service: GroundingService = request.app.state.grounding
        body = await _read(request, service)
        params, image, history = _to_ground(body)
    except ProblemError as problem:
        return _error_response(problem, request_id)
    completion_id = "chatcmpl-" + uuid.uuid4().hex
    if body.stream:
        queue: asyncio.Queue[str | None] = asyncio.Queue()

        async def on_text(delta: str) -> None:
            await queue.put(delta)

        async def run() -> GroundResponse:
            try:
                return await service.ground(
                    params,
                    image,
                    started=started,
                    request_id=request_id,
                    on_text=on_text,
                    history=history,
                )
            finally:
                await queue.put(None)

        task = asyncio.create_task(run())
        first = await queue.get()  # a refusal before the first token is still an HTTP error
        if first is None:
            await asyncio.wait({task})
        if first is None and task.exception() is not None:
            error = task.exception()
            if isinstance(error, ProblemError):
                return _error_response(error, request_id)
            raise error  # type: ignore[misc]
        events = _stream(service.name, task, queue, first, completion_id)
        return StreamingResponse(events, media_type="text/event-stream")
    try:
        response = await service.ground(
            params, image, started=started, request_id=request_id, history=history
        )
    except ProblemError as problem:
        return _error_response(problem, request_id)
    completion = ChatCompletion(
        id=completion_id,
        created=int(time.time()),
        model=response.model,
        choices=[Choice(message=AssistantMessage(content=assistant_content(response)))],
        usage=_usage(params, response),
        llmi3d=response,
    )
    return Response(completion.model_dump_json(), media_type="application/json")


async def _read(request: Request, service: GroundingService) -> ChatCompletionRequest:
    settings = service.settings
    content_type = request.headers.get("content-type", "")
    if not content_type.split(";")[0].strip().lower().endswith("json"):
        raise ProblemError(415, detail="send the request as application/json")
    try:
        async with asyncio.timeout(settings.body_timeout_s):
            raw = text_of(await request.body(), content_type)
    except TimeoutError:
        raise ProblemError(408, detail="the request body did not arrive in time") from None
    try:
        return ChatCompletionRequest.model_validate_json(raw)
    except ValidationError as exc:
        if any(e["type"] == "json_invalid" for e in exc.errors()):
            raise ProblemError(400, detail="the body is not valid JSON") from None
        raise from_validation_error(exc) from None


def _to_ground(body: ChatCompletionRequest) -> tuple[GroundParams, str, History]:
    """The grounding request inside a chat completion: the last user message's text, the
    latest image of any user message, and the earlier (user, assistant) turns as history."""
    turns = conversation(body.messages)
    if not turns:
        raise ProblemError(400, detail="messages need a user message")
    images = [url for m in body.messages if m.role == "user" for url in m.images()]
    if not images:
        raise ProblemError(400, detail="a user message needs an image_url part (a data URL)")
    text, last_answer = turns[-1]
    if not text or last_answer is not None:
        raise ProblemError(400, detail="the last message needs to be a user message with text")
    ext = body.llmi3d
    try:
        prompt = Prompt(text=text, box_2d=ext.box_2d, point_2d=ext.point_2d)
    except ValidationError as exc:
        raise from_validation_error(exc, ("body", "llmi3d")) from None
    history = tuple((q, a) for q, a in turns[:-1] if q and a is not None)
    params = GroundParams(camera=ext.camera, prompt=prompt, task=ext.task, include=ext.include)
    return params, images[-1], history


def _usage(params: GroundParams, response: GroundResponse) -> Usage:
    # Characters, not tokens: the model's byte tokenizer makes them nearly the same.
    prompt = len(params.prompt.text.encode("utf-8"))
    completion = len((response.answer or "").encode("utf-8"))
    return Usage(
        prompt_tokens=prompt, completion_tokens=completion, total_tokens=prompt + completion
    )


async def _stream(
    model: str,
    task: asyncio.Task[GroundResponse],
    queue: asyncio.Queue[str | None],
    first: str | None,
    completion_id: str,
) -> AsyncIterator[str]:
    created = int(time.time())

    def chunk(delta: Delta, finish: str | None = None, ext: GroundResponse | None = None) -> str:
        body = ChatCompletionChunk(
            id=completion_id,
            created=created,
            model=model,
            choices=[ChunkChoice(delta=delta, finish_reason=finish)],  # type: ignore[arg-type]
            llmi3d=ext,
        )
        return f"data: {body.model_dump_json(exclude_none=True)}\n\n"

    try:
        yield chunk(Delta(role="assistant", content=""))
        delta = first
        while delta is not None:
            yield chunk(Delta(content=delta))
            delta = await queue.get()
        try:
            response = await task
        except ProblemError as problem:  # the status line is sent: the error is an event
            body = openai_error(problem.status, problem.detail or problem.title)
            yield f"data: {json.dumps(body)}\n\n"
            return
        boxes = assistant_content(response.model_copy(update={"answer": None}))
        yield chunk(Delta(content=("\n" if response.answer else "") + boxes))
        yield chunk(Delta(), finish="stop", ext=response)
        yield "data: [DONE]\n\n"
    finally:
        if not task.done():  # the client went away mid-answer: stop generating
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, ProblemError):
                await task
