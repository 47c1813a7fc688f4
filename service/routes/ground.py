"""``POST /ground`` (DESIGN section 4): one image + prompt -> 3D boxes (or a VQA answer).

The request flow, cheapest refusals first:

1. API key (401), model ready (503), a queue slot reserved (503 + Retry-After) — before the body
   is even read, so an overloaded server spends nothing on a request it cannot take;
2. body: JSON (``GroundRequest`` with a data-URL image) or multipart (``image`` file part +
   ``request`` JSON part); size guard 413, content type 415, JSON syntax / UTF-8 400, schema 422,
   prompt length 413;
3. off the event loop: image bytes -> header -> pixel limit -> decode (400/413/415), camera and
   prompt checks against the image (422), ``Grounder.prepare`` (400 for bad prompt geometry);
4. the worker (batched forward), bounded by the request deadline (504); a client that hangs up
   is noticed and its item dropped before it runs;
5. geometry of the response from ``model/geometry.py`` (``detection_from_prediction``).
"""

from __future__ import annotations

import asyncio
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any

import httpx
import numpy as np
from fastapi import APIRouter, Depends, Request, Response
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from service.auth import RequireApiKey
from service.batcher import Outcome, Slot
from service.errors import ProblemError, from_validation_error, request_id_of
from service.images import decode_data_url, decode_image
from service.schemas import (
    CameraOut,
    GroundParams,
    GroundRequest,
    GroundResponse,
    ImageInfo,
    Problem,
    Timing,
    check_prompt_geometry,
    detection_from_prediction,
    resolve_camera,
)
from service.settings import Settings, get_settings
from service.worker import InferenceWorker

if TYPE_CHECKING:
    from model.inference import Grounder, GroundingInput, PreparedInput

router = APIRouter(tags=["grounding"])

SettingsDep = Annotated[Settings, Depends(get_settings)]
MAX_REQUEST_PART_BYTES = 256 * 1024  # the multipart "request" JSON part (prompt + camera)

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


def openapi_schemas() -> dict[str, Any]:
    """Component schemas for the hand-read request body (merged into the app's OpenAPI)."""
    schemas: dict[str, Any] = {}
    for model in (GroundRequest, GroundParams):
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(schema.pop("$defs", {}))
        schemas[model.__name__] = schema
    return schemas


@dataclass(frozen=True)
class _Prepared:
    prepared: PreparedInput
    K: np.ndarray  # (3, 3) intrinsics of the uploaded image
    camera: CameraOut
    width: int
    height: int
    decode_s: float
    preprocess_s: float  # decode + checks + Grounder.prepare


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
    started = time.monotonic()
    deadline = started + settings.request_timeout_s
    request_id = request_id_of(request.scope)
    worker = ready_worker(request)
    with worker.check_capacity() as slot:
        params, image = await _read_body(request, settings)
        _check_text(params, request.app.state.max_prompt_chars)
        if isinstance(image, str) and _is_url(image):
            image = await _fetch_image(image, settings)
        grounder: Grounder = request.app.state.grounder
        pool = request.app.state.preprocess_pool
        if pool is None:
            ready = await run_in_threadpool(
                prepare_request, params, image, settings, prepare=grounder.prepare
            )
        else:  # a separate process: this one's GIL stays with the model (service/preprocess.py)
            from service.preprocess import run_prepare_request

            future = pool.submit(run_prepare_request, params, image, settings)
            ready = await asyncio.wrap_future(future)
        outcome = await _run(request, worker, slot, params, ready, deadline, request_id)

    finish = time.perf_counter()
    if params.task == "vqa":
        answer, prediction = outcome.value
        predictions = [prediction] if prediction is not None else []
    else:
        answer, predictions = None, [outcome.value]
    include = set(params.include)
    detections = [
        detection_from_prediction(p, ready.K, ready.width, ready.height, include)
        for p in predictions
    ]
    metrics = request.app.state.metrics
    metrics.observe_stage("decode", ready.decode_s)
    metrics.observe_stage("preprocess", ready.preprocess_s)
    metrics.observe_stage("postprocess", time.perf_counter() - finish)
    total = time.monotonic() - started
    metrics.observe_stage("total", total)
    body = GroundResponse(
        id=uuid.uuid4().hex,
        model=grounder.name,
        image=ImageInfo(width=ready.width, height=ready.height),
        camera=ready.camera,
        answer=answer,
        detections=detections,
        timing_ms=Timing(
            queue=1000 * outcome.queue_s,
            preprocess=1000 * ready.preprocess_s,
            model=1000 * outcome.model_s,
            total=1000 * total,
        ),
        batch_size=outcome.batch_size,
    )
    return Response(body.model_dump_json(), media_type="application/json")


# ---- body ----------------------------------------------------------------------------------


async def _read_body(request: Request, settings: Settings) -> tuple[GroundParams, str | bytes]:
    media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if media_type == "application/json" or media_type.endswith("+json"):
        body = await request.body()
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


def _check_text(params: GroundParams, limit: int) -> None:
    text = params.prompt.text
    n_bytes = len(text.encode("utf-8"))
    if len(text) > limit or n_bytes > limit:
        raise ProblemError(
            413,
            detail=f"prompt text is {len(text)} characters ({n_bytes} UTF-8 bytes), "
            f"over the limit of {limit}",
        )


# ---- image URLs (opt-in) -------------------------------------------------------------------


def _is_url(image: str) -> bool:
    return image[:8].lower().startswith(("http://", "https://"))


async def _fetch_image(url: str, settings: Settings) -> bytes:
    """GET an image URL when ``allow_image_urls`` is on: size-capped, time-capped, no redirects."""
    if not settings.allow_image_urls:
        raise ProblemError(
            400,
            detail="fetching image URLs is disabled on this server (LLMI3D_ALLOW_IMAGE_URLS); "
            "send the image as a data URL or a multipart file",
        )
    limit = settings.max_image_bytes
    try:
        async with (
            httpx.AsyncClient(timeout=settings.image_url_timeout_s, follow_redirects=False) as c,
            c.stream("GET", url) as response,
        ):
            if response.status_code != 200:
                raise ProblemError(400, detail=f"image URL answered {response.status_code}")
            chunks, size = [], 0
            async for chunk in response.aiter_bytes():
                size += len(chunk)
                if size > limit:
                    raise ProblemError(413, detail=f"image at URL is over {limit} bytes")
                chunks.append(chunk)
            return b"".join(chunks)
    except httpx.HTTPError as exc:
        detail = f"could not fetch the image URL ({type(exc).__name__})"
        raise ProblemError(400, detail=detail) from None


# ---- preparation (thread pool) -------------------------------------------------------------


def prepare_request(
    params: GroundParams,
    image: str | bytes,
    settings: Settings,
    *,
    prepare: Callable[[GroundingInput], PreparedInput],
) -> _Prepared:
    """Decode the image, resolve the camera, check the prompt, `prepare` (Grounder.prepare)."""
    from model.inference import GroundingInput

    started = time.perf_counter()
    data = decode_data_url(image) if isinstance(image, str) else image
    pixels = decode_image(data, settings)  # (H, W, 3) RGB
    decoded = time.perf_counter()
    height, width = pixels.shape[:2]
    K, camera = resolve_camera(params.camera, width, height)
    prompt = params.prompt
    check_prompt_geometry(prompt, width, height)
    item = GroundingInput(
        image=pixels,
        K=K,
        text=prompt.text,
        box_2d=prompt.box_2d,
        point_2d=prompt.point_2d,
        task=params.task,
        ground_plane=camera.ground_plane,
    )
    try:
        prepared = prepare(item)
    except ValueError as exc:  # Grounder.prepare's messages are written for the client
        raise ProblemError(400, detail=str(exc)) from None
    return _Prepared(
        prepared=prepared,
        K=K,
        camera=camera,
        width=width,
        height=height,
        decode_s=decoded - started,
        preprocess_s=time.perf_counter() - started,
    )


# ---- the worker ----------------------------------------------------------------------------


async def _run(
    request: Request,
    worker: InferenceWorker,
    slot: Slot,
    params: GroundParams,
    ready: _Prepared,
    deadline: float,
    request_id: str,
) -> Outcome:
    gone = threading.Event()
    watcher = asyncio.create_task(_watch_disconnect(request.receive, gone.set))
    submit = worker.submit_answer if params.task == "vqa" else worker.submit_ground
    future = submit(ready.prepared, deadline, gone.is_set, slot=slot, request_id=request_id)
    try:
        return await asyncio.wait_for(asyncio.shield(future), max(deadline - time.monotonic(), 0))
    except TimeoutError:
        raise ProblemError(
            504,
            detail=f"no result within the request deadline ({worker.settings.request_timeout_s} s)",
        ) from None
    except ProblemError:
        raise
    except Exception:  # the batcher logged it with the request id; the client sees no details
        raise ProblemError(500, "Internal Server Error", "internal error") from None
    finally:
        gone.set()  # past this point nobody waits: the worker drops the item if not yet run
        future.cancel()
        watcher.cancel()


async def _watch_disconnect(receive: Callable[[], Any], on_disconnect: Callable[[], None]) -> None:
    """After the body is read, the next ASGI message can only be ``http.disconnect``."""
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            on_disconnect()
            return
