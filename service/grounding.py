"""One grounding pipeline for every transport (DESIGN sections 4-6; vLLM's serving-class pattern).

``POST /ground``, the WebSocket ``ground.request`` and ``chat.message``, the OpenAI-compatible
``/v1/chat/completions``, the preprocessing process pool and ``llmi3d ground`` (in-process) all
go through ``GroundingService``; the transports only read their frames and write their answers.

    check_text -> image_bytes (data URL / URL fetch) -> [queue slot] -> prepare (decode, pixel
    lease, camera, prompt checks, Grounder.prepare; thread or process pool) -> run (the batcher
    for task "ground", the chat engine for every generation) -> response

Errors are ``ProblemError``s, mapped once here: 504 past the deadline, 500 (details logged, never
shown) for a model fault, 503 when the queue, the generation slots or the pixel budget are full.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import time
import uuid
from collections.abc import Awaitable, Callable, Sequence
from typing import TYPE_CHECKING, Any

import anyio
import numpy as np

from service.batcher import Outcome, Slot
from service.chat_engine import ChatEngine, GenerationError
from service.clock import Clock, first_of
from service.errors import ProblemError
from service.fetch import fetch_image
from service.images import PixelBudget, check_image_limits, decode_data_url
from service.metrics import Metrics
from service.preparation import (
    History,
    Prepared,
    Result,
    SessionImage,
    decode_session_image,
    model_prepare,
    prepare_request,
)
from service.protocol import Camera, Detection, GroundParams, GroundResponse, Prompt
from service.request_geometry import check_prompt_geometry
from service.responses import detection_from_prediction, ground_response
from service.settings import Settings

if TYPE_CHECKING:
    from concurrent.futures import Executor

    from model.network.inputs import PreparedInput
    from model.pipeline.grounder import Grounder
    from model.pipeline.prediction import Box3DPrediction
    from model.pipeline.scene_qa import Plan, SceneQA
    from service.worker import InferenceWorker

logger = logging.getLogger(__name__)

OnText = Callable[[str], Awaitable[None]]

__all__ = ["GroundingService", "History", "SessionImage", "ground_local", "load_grounder"]


# ---- the service ---------------------------------------------------------------------------


class GroundingService:
    """The transport-free grounding pipeline around one worker (batcher) and chat engine."""

    def __init__(
        self,
        grounder: Grounder,
        settings: Settings,
        worker: InferenceWorker,
        engine: ChatEngine,
        *,
        metrics: Metrics | None = None,
        budget: PixelBudget | None = None,
        pool: Executor | None = None,
        max_prompt_chars: int | None = None,
    ) -> None:
        self.grounder = grounder
        self.clock: Clock = worker.clock  # deadlines: the batcher's clock
        self.settings = settings
        self.worker = worker
        self.engine = engine
        self.metrics = metrics
        self.budget = budget or PixelBudget(settings.max_pixels_in_flight)
        self.pool = pool  # service/preprocess.py: prepare_request in other processes
        self.in_flight = 0  # requests inside ground() (event loop only)
        limit = settings.max_prompt_chars
        self.max_prompt_chars = max_prompt_chars or min(limit, grounder.config.max_text_bytes)
        # VQA answered from the 3D boxes (model/pipeline/scene_qa.py) when the model card says
        # "structured"; otherwise the chat engine generates the LLM's answer.
        self.scene_qa: SceneQA | None = None
        if getattr(grounder, "vqa_answers", "generated") == "structured":
            from model.pipeline.scene_qa import SceneQA

            self.scene_qa = SceneQA(grounder)

    @property
    def structured_vqa(self) -> bool:
        """Whether VQA answers come from the 3D boxes (the same over every transport)."""
        return self.scene_qa is not None

    @classmethod
    def start(
        cls,
        grounder: Grounder,
        settings: Settings,
        metrics: Metrics,
        *,
        engine_metrics: Any = None,
        pool: Executor | None = None,
        warmup: bool = True,
        clock: Clock | None = None,
    ) -> GroundingService:
        """Start the inference worker with the chat engine attached (blocks until warm)."""
        from service.worker import InferenceWorker

        worker = InferenceWorker(grounder, settings, metrics, clock)
        config = grounder.config
        # Below the model's own budget, so a capped answer still gets its <pos> + box.
        max_new = max(1, min(settings.chat_max_new_tokens, config.max_new_tokens - 1))
        engine = ChatEngine(
            grounder,
            max_batch=settings.max_batch_size,
            max_new_tokens=max_new,
            metrics=engine_metrics,
            notify=worker.wake,
        )
        worker.attach(engine)
        worker.start(warmup=warmup)
        worker.wait_ready()
        budget = PixelBudget(settings.max_pixels_in_flight, metrics.decoded_pixels.set)
        return cls(grounder, settings, worker, engine, metrics=metrics, budget=budget, pool=pool)

    @property
    def name(self) -> str:
        return self.grounder.name

    # ---- steps ----

    def check_text(self, text: str) -> None:
        """413 when the prompt is over the model's context (characters or UTF-8 bytes)."""
        limit, n_bytes = self.max_prompt_chars, len(text.encode("utf-8"))
        if len(text) > limit or n_bytes > limit:
            raise ProblemError(
                413,
                detail=f"prompt text is {len(text)} characters ({n_bytes} UTF-8 bytes), "
                f"over the limit of {limit}",
            )

    async def image_bytes(self, image: str | bytes) -> bytes:
        """The image file's bytes from a data URL, raw bytes, or (opt-in) an http(s) URL."""
        if isinstance(image, bytes):
            return image
        if image[:8].lower().startswith(("http://", "https://")):
            settings = self.settings
            if not settings.allow_image_urls:
                raise ProblemError(
                    400,
                    detail="fetching image URLs is disabled on this server "
                    "(LLMI3D_ALLOW_IMAGE_URLS); send the image as a data URL or a multipart file",
                )
            return await fetch_image(
                image, max_bytes=settings.max_image_bytes, timeout_s=settings.image_url_timeout_s
            )
        if len(image) < 1024 * 1024:  # base64 of up to ~750 KB: cheaper than a thread hop
            return decode_data_url(image)
        return await anyio.to_thread.run_sync(decode_data_url, image)

    async def decode_image(self, image: str, camera: Camera | None) -> SessionImage:
        """A chat session's image, decoded and leased (release it when it is replaced)."""
        data = await self.image_bytes(image)
        decode = functools.partial(decode_session_image, data, camera, self.settings, self.budget)
        return await anyio.to_thread.run_sync(decode)

    async def with_camera(self, image: SessionImage, camera: Camera | None) -> SessionImage:
        """The same pixels under other intrinsics; the new object holds ``image``'s lease."""
        moved = decode_session_image(image.pixels, camera, self.settings, None)
        moved.lease = image.lease
        return moved

    async def prepare(
        self, params: GroundParams, image: bytes | SessionImage, history: History = ()
    ) -> Prepared:
        """Decode + checks + ``Grounder.prepare``, off the event loop: in this process's thread
        pool, or in the process pool when there is one and other requests are in flight (a
        lone request skips the pickling round trip; under load the pool frees this GIL).
        A structured VQA question is planned (``SceneQA.plan``: parse, detect, box prompts)."""
        structured = params.task == "vqa" and self.scene_qa is not None
        local = self.pool is None or isinstance(image, SessionImage) or history or structured
        if local or self.in_flight <= 1:
            prepare = self.scene_qa.plan if structured else self.grounder.prepare  # type: ignore[union-attr]
            return await anyio.to_thread.run_sync(
                functools.partial(
                    prepare_request,
                    params,
                    image,
                    self.settings,
                    self.budget,
                    prepare=prepare,
                    history=history,
                )
            )
        # another process decodes: lease the header's pixel count here, where the budget lives
        header = check_image_limits(image, self.settings)
        lease = self.budget.lease(header.width * header.height)
        try:
            from service.preprocess import run_prepare_request

            future = self.pool.submit(run_prepare_request, params, image, self.settings)
            ready: Prepared = await asyncio.wrap_future(future)
        except BaseException:
            lease.release()
            raise
        ready.lease = lease
        return ready

    async def prepare_turn(
        self, image: SessionImage, prompt: Prompt, history: list[tuple[str, str]]
    ) -> PreparedInput:
        """A chat turn: the question with as much history as the context takes."""
        check_prompt_geometry(prompt, image.width, image.height)
        prepare = functools.partial(
            model_prepare, self.grounder.prepare, image, prompt, "vqa", tuple(history)
        )
        return await anyio.to_thread.run_sync(prepare)

    async def run(
        self,
        params: GroundParams,
        ready: Prepared,
        *,
        deadline: float,
        is_cancelled: Callable[[], bool] = lambda: False,
        request_id: str = "",
        on_text: OnText | None = None,
        slot: Slot | None = None,
    ) -> Result:
        """The model's answer for a prepared request: the batcher (ground; in ``slot`` when
        one was reserved before preparing) or the engine (vqa, its text deltas to ``on_text``
        as they are decoded)."""
        if params.task == "vqa" and self.scene_qa is not None:
            return await self._answer(ready.prepared, deadline, is_cancelled, on_text, request_id)
        if params.task == "vqa":
            return await self._generate(ready.prepared, deadline, is_cancelled, on_text)
        slot = slot or self.worker.check_capacity()
        future = self.worker.submit_ground(
            ready.prepared, deadline, is_cancelled, slot=slot, request_id=request_id
        )
        outcome: Outcome = await self._await(future, deadline)
        return Result(None, [outcome.value], outcome.queue_s, outcome.model_s, outcome.batch_size)

    async def _answer(
        self,
        plan: Plan,
        deadline: float,
        is_cancelled: Callable[[], bool],
        on_text: OnText | None,
        request_id: str,
    ) -> Result:
        """A structured VQA answer: every candidate's box prompt through the batcher (batched
        with other requests), the answer written from the boxes, the objects it used read
        again zoomed (`SceneQA.read_again`, the detector in a worker thread) and their box
        prompts through the batcher again, the answer settled on those (`SceneQA.settle`),
        sent as one text delta."""
        qa = self.scene_qa
        assert qa is not None
        started = time.perf_counter()

        async def ground(items: Sequence[PreparedInput]) -> list[Outcome]:
            futures = [
                self.worker.submit_ground(item, deadline, is_cancelled, request_id=request_id)
                for item in items
            ]
            return [await self._await(f, deadline) for f in futures]

        outcomes = await ground(plan.inputs)
        boxes = [o.value for o in outcomes]
        answer = qa.finish(plan, boxes)
        again: dict[int, PreparedInput] = {}
        if answer.used:  # the detector's re-read off the event loop
            again = await anyio.to_thread.run_sync(qa.read_again, plan, answer, boxes)
        regrounded = await ground(list(again.values()))
        answer = qa.settle(plan, answer, boxes, again, [o.value for o in regrounded])
        outcomes += regrounded
        if on_text is not None:
            await on_text(answer.text)
        queue_s = max((o.queue_s for o in outcomes), default=0.0)
        batch = max((o.batch_size for o in outcomes), default=0)
        return Result(answer.text, list(answer.used), queue_s, time.perf_counter() - started, batch)

    async def _generate(
        self,
        prepared: PreparedInput,
        deadline: float,
        is_cancelled: Callable[[], bool],
        on_text: OnText | None,
    ) -> Result:
        if self.engine.active >= self.settings.max_queue:
            raise ProblemError(
                503,
                detail=f"too many answers are being generated ({self.settings.max_queue})",
                headers={"Retry-After": "1"},
            )
        key = ("ground", uuid.uuid4().hex)  # never collides with a chat session's ids
        started = time.perf_counter()
        stream = self.engine.submit(prepared, key)

        async def answer() -> tuple[str, Box3DPrediction | None]:
            detection, text = None, ""
            async for event in stream:
                if event.text_delta and on_text is not None:
                    await on_text(event.text_delta)
                if event.detection is not None:
                    detection = event.detection
                if event.done:
                    text = event.answer or ""
                if is_cancelled():
                    break
            return text, detection

        try:
            text, detection = await self._await(asyncio.ensure_future(answer()), deadline)
        finally:
            self.engine.cancel(key)  # a no-op once it finished
        model_s = time.perf_counter() - started
        predictions = [detection] if detection is not None else []
        return Result(text, predictions, stream.ttft_s or 0.0, model_s, 1)

    async def _await(self, future: Awaitable[Any], deadline: float) -> Any:
        """The one error mapping: 504 past the deadline, 500 (logged elsewhere) for a fault."""
        task = asyncio.ensure_future(future)
        try:
            if not await first_of(task, self.clock, deadline):
                timeout = self.settings.request_timeout_s
                raise ProblemError(504, detail=f"no result within the deadline ({timeout} s)")
            return task.result()
        except (ProblemError, asyncio.CancelledError):
            raise
        except GenerationError as exc:
            raise ProblemError(500, detail=str(exc)) from None
        except Exception:  # logged by the batcher / engine with the request id
            raise ProblemError(500, detail="internal error") from None
        finally:
            task.cancel()

    def response(
        self, params: GroundParams, ready: Prepared, result: Result, started: float
    ) -> GroundResponse:
        """The ``/ground`` response body (``service/responses.py``: the one box-to-JSON
        conversion); its stages go to the metrics."""
        finish = time.perf_counter()
        include = set(params.include)
        # A caption's chosen box and the rest of its category; none when it was not found.
        shown = [q for p in result.predictions if p.found for q in (p, *p.alternatives)]
        detections = [
            detection_from_prediction(p, ready.K, ready.width, ready.height, include) for p in shown
        ]
        resolution = next((p.resolution for p in result.predictions if p.resolution), None)
        total = self.clock() - started
        if self.metrics is not None:
            self.metrics.observe_stage("decode", ready.decode_s)
            self.metrics.observe_stage("preprocess", ready.preprocess_s)
            self.metrics.observe_stage("postprocess", time.perf_counter() - finish)
            self.metrics.observe_stage("total", total)
        return ground_response(self.grounder.name, ready, result, detections, total, resolution)

    def detection(
        self, prediction: Box3DPrediction, image: SessionImage, include: set[str]
    ) -> Detection:
        """One streamed box (a chat answer's ``<pos>``) as the wire ``Detection``, by the same
        conversion as ``response``; 422 when it is not finite for the image's intrinsics."""
        return detection_from_prediction(prediction, image.K, image.width, image.height, include)

    async def ground(
        self,
        params: GroundParams,
        image: str | bytes | SessionImage,
        *,
        started: float | None = None,
        is_cancelled: Callable[[], bool] = lambda: False,
        request_id: str = "",
        on_text: OnText | None = None,
        history: History = (),
    ) -> GroundResponse:
        """The whole pipeline for one request; ``started`` (on ``self.clock``) starts its
        deadline (default: now); a VQA answer's text deltas go to ``on_text`` as decoded;
        ``history``: a conversation's earlier turns (the OpenAI endpoint's messages)."""
        started = self.clock() if started is None else started
        deadline = started + self.settings.request_timeout_s
        self.check_text(params.prompt.text)
        if type(params) is not GroundParams:  # a GroundRequest: drop its copy of the image
            params = GroundParams.model_construct(
                **{name: getattr(params, name) for name in GroundParams.model_fields}
            )
        self.in_flight += 1
        try:
            return await self._ground(
                params, image, started, deadline, is_cancelled, request_id, on_text, history
            )
        finally:
            self.in_flight -= 1

    async def _ground(
        self,
        params: GroundParams,
        image: str | bytes | SessionImage,
        started: float,
        deadline: float,
        is_cancelled: Callable[[], bool],
        request_id: str,
        on_text: OnText | None,
        history: History,
    ) -> GroundResponse:
        if not isinstance(image, SessionImage):
            image = await self.image_bytes(image)
        # The queue slot is reserved once the body is in and before decoding (DESIGN 6): a
        # full queue answers 503 without spending a decode and a detector pass on it, and the
        # batcher sees requests being prepared. The slot is released if preparing fails.
        slot = self.worker.check_capacity() if params.task != "vqa" else None
        with slot or contextlib.nullcontext():
            ready = await self.prepare(params, image, history)
            try:
                result = await self.run(
                    params,
                    ready,
                    deadline=deadline,
                    is_cancelled=is_cancelled,
                    request_id=request_id,
                    on_text=on_text,
                    slot=slot,
                )
                return self.response(params, ready, result, started)
            finally:
                if ready.lease is not None:
                    ready.lease.release()


def load_grounder(model: str) -> Grounder:
    """A registry name or checkpoint path (``Grounder.from_pretrained``), its 2D detector on
    the server's ``detector_threads`` (``LLMI3D_DETECTOR_THREADS``, else one per core)."""
    from model.pipeline.grounder import Grounder

    return Grounder.from_pretrained(model, detector_threads=Settings().detector_threads)


def ground_local(
    grounder: Grounder,
    params: GroundParams,
    image: bytes | np.ndarray,
    settings: Settings | None = None,
) -> GroundResponse:
    """``llmi3d ground`` without ``--url``: the server's pipeline (worker, batcher, engine) in
    this process. ``image``: file bytes, or (H, W, 3) RGB pixels the CLI decoded itself."""
    settings = settings or Settings(
        max_wait_ms=0, max_image_pixels=10**9, max_pixels_in_flight=10**9
    )
    service = GroundingService.start(grounder, settings, Metrics(), warmup=False)
    try:
        if isinstance(image, np.ndarray):
            image = decode_session_image(image, params.camera, settings, None)
        return asyncio.run(service.ground(params, image))
    finally:
        service.worker.drain(timeout=5.0)
