"""``POST /ground`` (DESIGN section 4): one image + prompt -> 3D boxes (or a VQA answer).

This module is the HTTP transport only: API key (401), model ready (503), then the body under
``body_timeout_s`` (408): JSON (``GroundRequest`` with a data-URL image, in the ``charset`` the
client names) or multipart (``image`` file part + ``request`` JSON part); size guard 413,
content type 415, JSON syntax / encoding 400, schema 422. Everything after that (prompt length,
queue slot, decode and pixel budget, camera and prompt checks, the model, the deadline, the
response geometry) is ``service.grounding.GroundingService.ground``, shared with every other
transport. A client that hangs up is noticed and its item dropped before it runs.
"""

from __future__ import annotations

import asyncio
import codecs
import threading
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Request, Response
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from service.auth import RequireApiKey
from service.errors import ProblemError, from_validation_error, request_id_of
from service.grounding import GroundingService
from service.protocol import GroundParams, GroundRequest, GroundResponse, Problem
from service.settings import Settings, get_settings
from service.worker import InferenceWorker

router = APIRouter(tags=["grounding"])

SettingsDep = Annotated[Settings, Depends(get_settings)]
MAX_REQUEST_PART_BYTES = 256 * 1024  # the multipart "request" JSON part (prompt + camera)
INLINE_PARSE_BYTES = 1024 * 1024  # bodies up to this are parsed on the loop (~1 ms at most)

_PROBLEM = {"model": Problem, "content": {"application/problem+json": {}}}
_ERRORS: dict[int | str, dict[str, Any]] = {
    status: {**_PROBLEM, "description": description}
    for status, description in {
        400: "undecodable image, malformed JSON, or bad prompt geometry",
        401: "missing or invalid API key (when keys are configured)",
        413: "image over the byte or pixel limit, or prompt text too long",
        415: "unsupported media type",
        422: "schema violation (unknown field, bad focal length, box outside the image, ...)",
        503: "queue full, model loading or server draining (see Retry-After)",
        504: "the request deadline passed",
    }.items()
}
_REQUEST_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/GroundRequest"}},
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["image", "request"],
                "properties": {
                    "image": {"type": "string", "format": "binary"},
                    "request": {"$ref": "#/components/schemas/GroundParams"},
                },
            },
            "encoding": {"request": {"contentType": "application/json"}},
        },
    },
}


def openapi_schemas(*models: type[BaseModel]) -> dict[str, Any]:
    """Component schemas of hand-read request bodies (merged into the app's OpenAPI); by
    default /ground's."""
    schemas: dict[str, Any] = {}
    for model in models or (GroundRequest, GroundParams):
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(schema.pop("$defs", {}))
        schemas[model.__name__] = schema
    return schemas


def ready_worker(request: Request) -> InferenceWorker:
    """The running worker, or 503 while loading / draining / after a failed load."""
    state = request.app.state
    if not state.ready or state.worker is None:
        detail = {
            "loading": "the model is still loading",
            "draining": "the server is shutting down",
        }.get(state.status, "the model is not available")
        raise ProblemError(503, detail=detail, headers={"Retry-After": "2"})
    return state.worker


@router.post(
    "/ground",
    summary="Ground a caption (or answer a question) in 3D",
    response_model=GroundResponse,
    responses=_ERRORS,
    dependencies=[RequireApiKey],
    openapi_extra={"requestBody": _REQUEST_BODY},
)
async def ground(request: Request, settings: SettingsDep) -> Response:
    with request.app.state.metrics.inflight.track_inprogress():
        return await _ground(request, settings)


async def _ground(request: Request, settings: Settings) -> Response:
    started = ready_worker(request).clock()
    service: GroundingService = request.app.state.grounding
    # The body first, under its own deadline; only then a queue slot (service.ground): a client
    # trickling its upload holds a connection, never a place in the queue.
    try:
        async with asyncio.timeout(settings.body_timeout_s):
            params, image = await _read_body(request, settings)
    except TimeoutError:
        raise ProblemError(
            408,
            detail=f"the request body did not arrive within {settings.body_timeout_s:g} s",
            headers={"Connection": "close"},
        ) from None
    gone = threading.Event()
    watcher = asyncio.create_task(_watch_disconnect(request.receive, gone.set))
    try:
        body = await service.ground(
            params,
            image,
            started=started,
            is_cancelled=gone.is_set,
            request_id=request_id_of(request.scope),
        )
    finally:
        gone.set()  # past this point nobody waits: the worker drops the item if not yet run
        watcher.cancel()
    return Response(body.model_dump_json(), media_type="application/json")


# ---- body ----------------------------------------------------------------------------------


async def _read_body(request: Request, settings: Settings) -> tuple[GroundParams, str | bytes]:
    content_type = request.headers.get("content-type", "")
    media_type = content_type.split(";")[0].strip().lower()
    if media_type == "application/json" or media_type.endswith("+json"):
        body = text_of(await request.body(), content_type)
        if len(body) <= INLINE_PARSE_BYTES:  # pydantic holds the GIL: a thread hop buys nothing
            parsed = _parse_json(GroundRequest, body, ("body",))
        else:  # a long parse would stall every other connection on the loop
            parsed = await run_in_threadpool(_parse_json, GroundRequest, body, ("body",))
        assert isinstance(parsed, GroundRequest)
        return parsed, parsed.image
    if media_type == "multipart/form-data":
        return await _read_multipart(request)
    raise ProblemError(
        415,
        detail=f"content type {media_type or '(none)'!r} is not supported; "
        "send application/json or multipart/form-data",
    )


async def _read_multipart(request: Request) -> tuple[GroundParams, bytes]:
    # Two files at most: the image, and the request JSON when sent as a file (curl -F request=@x).
    form = await request.form(max_files=2, max_fields=2, max_part_size=MAX_REQUEST_PART_BYTES)
    try:
        unknown = sorted(set(form.keys()) - {"image", "request"})
        missing = [name for name in ("image", "request") if name not in form]
        if unknown or missing:
            errors = [
                {"loc": ["body", name], "msg": "Field required", "type": "missing"}
                for name in missing
            ] + [
                {
                    "loc": ["body", name],
                    "msg": "Extra inputs are not permitted",
                    "type": "extra_forbidden",
                }
                for name in unknown
            ]
            raise ProblemError(
                422,
                detail="multipart body needs exactly the parts 'image' and 'request'",
                errors=errors,
            )
        image, raw = form["image"], form["request"]
        if not isinstance(image, UploadFile):
            raise ProblemError(
                422,
                detail="the 'image' part must be a file",
                errors=[{"loc": ["body", "image"], "msg": "must be a file part", "type": "file"}],
            )
        if isinstance(raw, UploadFile):
            raw = await raw.read()
        data = await image.read()
    finally:
        await form.close()
    params = await run_in_threadpool(_parse_json, GroundParams, raw, ("body", "request"))
    assert isinstance(params, GroundParams)
    return params, data


def text_of(body: bytes, content_type: str) -> str | bytes:
    """The body as text in the ``charset`` the client named (415 for one Python lacks); bytes
    (JSON's own UTF-8 / UTF-16 detection) when it named none or UTF-8."""
    charset = ""
    for part in content_type.split(";")[1:]:
        name, _, value = part.partition("=")
        if name.strip().lower() == "charset":
            charset = value.strip().strip('"').lower()
    if charset in ("", "utf-8", "utf8"):
        return body
    try:
        codecs.lookup(charset)
    except LookupError:
        raise ProblemError(415, detail=f"charset {charset[:40]!r} is not supported") from None
    try:
        return body.decode(charset)
    except UnicodeDecodeError:
        raise ProblemError(400, detail=f"the body is not valid {charset}") from None


def _parse_json(model: type[BaseModel], raw: str | bytes, prefix: tuple[str, ...]) -> BaseModel:
    """Validate JSON; a syntax or UTF-8 error is a 400, a schema violation a 422."""
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        syntax = [e for e in exc.errors(include_input=False) if e["type"] == "json_invalid"]
        if syntax:
            reason = str(syntax[0].get("ctx", {}).get("error", "invalid JSON"))
            raise ProblemError(400, detail=f"the body is not valid JSON: {reason}") from None
        raise from_validation_error(exc, prefix) from None


async def _watch_disconnect(receive: Callable[[], Any], on_disconnect: Callable[[], None]) -> None:
    """After the body is read, the next ASGI message can only be ``http.disconnect``."""
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            on_disconnect()
            return
