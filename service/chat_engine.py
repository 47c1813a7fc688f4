"""Continuous batching of VQA decoding across chat sessions (DESIGN sections 2.4, 5 and 6).

A VQA answer is generated token by token (the answer text, then `<pos>` and the 3D Query give the
box, DESIGN section 2.2). Decoding one token is a matrix-vector product per layer, so a lone
session leaves most of the hardware idle; stacking the decoding steps of many sessions into one
batched forward is what makes chat scale. `ChatEngine` does that, the way Orca / vLLM style
"continuous batching" does:

- every request becomes a `Generation` (model/pipeline/grounder.py) that owns its own KV cache;
- requests that arrived together are prefilled together (`Grounder.start`);
- each `run_step()` advances *all* live generations by one token in one `Grounder.step` call;
- a generation joins the batch at the next step after its prefill and leaves it the step it is
  done or cancelled, so short answers never wait for long ones;
- at most `max_batch` generations decode together; the rest wait their turn in arrival order.

The engine is a *stepper* of `service.worker.InferenceWorker`: the worker thread owns the model
and calls `run_step()` between grounding batches whenever `has_work()` is true. Everything the
event loop touches (`submit`, `cancel`) only takes a lock and appends; events travel back to the
session's asyncio queue through `loop.call_soon_threadsafe`.

A bad request fails only itself: a batched prefill that raises is retried item by item and only
the item that still raises gets an error. A decoding step that raises is a model-wide fault
(see `ChatEngine._step`) and fails the generations in it; the engine and worker keep running.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections import deque
from collections.abc import AsyncIterator, Callable, Hashable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, cast

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

if TYPE_CHECKING:  # the engine handles the model's events; importing it would load torch
    from model.pipeline.generation import StepEvent

logger = logging.getLogger(__name__)


class ChatGrounder(Protocol):
    """The part of `model.pipeline.grounder.Grounder` the engine needs (fakes in tests fill it
    too)."""

    def start(self, batch: list[Any]) -> list[Any]: ...

    def step(self, live: list[Any]) -> list[StepEvent]: ...


class GenerationError(RuntimeError):
    """A generation failed inside the model; the message is safe to show a client."""


class ChatMetrics:
    """Prometheus series of the chat path (`llmi3d_chat_*`), on the service's registry."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        registry = registry if registry is not None else CollectorRegistry()
        self.active_sessions = Gauge(
            "llmi3d_chat_active_sessions", "Open WebSocket /chat sessions.", registry=registry
        )
        self.tokens = Counter(
            "llmi3d_chat_tokens", "Tokens decoded for /chat answers.", registry=registry
        )  # exported as llmi3d_chat_tokens_total
        self.step_batch_size = Histogram(
            "llmi3d_chat_step_batch_size",
            "Generations advanced together in one decoding step.",
            buckets=(1, 2, 4, 8, 16, 32, 64, 128),
            registry=registry,
        )
        self.ttft = Histogram(
            "llmi3d_chat_ttft_seconds",
            "Time from a chat.message being queued to its first decoded token.",
            buckets=(0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0),
            registry=registry,
        )
        self.generations = Counter(
            "llmi3d_chat_generations",
            "Finished chat generations by outcome.",
            ["status"],
            registry=registry,
        )  # exported as llmi3d_chat_generations_total{status=completed|cancelled|failed}


@dataclass
class _Job:
    """One request's life inside the engine (worker-thread state, guarded by the engine lock)."""

    request_id: Hashable  # the caller's key: (session id, the client's request_id), ...
    prepared: Any
    stream: GenerationStream
    queued_at: float
    generation: Any = None  # the Grounder's Generation once prefilled
    tokens: int = 0  # decoding steps delivered
    cancelled: bool = False


_END = object()  # sentinel pushed after the last event of a stream


class GenerationStream:
    """Async iterator over one generation's `StepEvent`s, fed from the worker thread.

    It ends after the event with `done=True`, ends early (with `cancelled` set) when the request
    is cancelled, and raises `GenerationError` when the model failed on this generation.
    """

    def __init__(self, request_id: Hashable, loop: asyncio.AbstractEventLoop) -> None:
        self.request_id = request_id
        self.cancelled = False
        self.tokens = 0  # decoding steps delivered so far
        self.queued_at = time.perf_counter()
        self.first_token_at: float | None = None
        self._loop = loop
        self._queue: asyncio.Queue[object] = asyncio.Queue()
        self._finished = False

    @property
    def ttft_s(self) -> float | None:
        """Seconds from submit to the first decoded token, once there was one."""
        if self.first_token_at is None:
            return None
        return self.first_token_at - self.queued_at

    def __aiter__(self) -> AsyncIterator[StepEvent]:
        return self

    async def __anext__(self) -> StepEvent:
        if self._finished:
            raise StopAsyncIteration
        item = await self._queue.get()
        if item is _END:
            self._finished = True
            raise StopAsyncIteration
        if isinstance(item, BaseException):
            self._finished = True
            raise item
        event = cast("StepEvent", item)  # the queue holds events, errors and _END only
        self.tokens += 1
        if self.first_token_at is None:
            self.first_token_at = time.perf_counter()
        if event.done:
            self._finished = True
        return event

    # --- called from the worker thread -------------------------------------------------------

    def _post(self, item: object) -> None:
        try:
            self._loop.call_soon_threadsafe(self._queue.put_nowait, item)
        except RuntimeError:  # the event loop has closed: nobody is listening any more
            logger.debug("dropped an event for %s: event loop closed", self.request_id)


class ChatEngine:
    """Continuous batching of VQA generations; a stepper run by the inference worker thread.

    Args:
        grounder: the model (`start` for batched prefill, `step` for one batched decoding step).
        max_batch: most generations prefilled or decoded together in one call (>= 1).
        max_new_tokens: most answer tokens per generation. At the cap the engine feeds `<pos>`
            next, so the answer still ends with its box; keep it below the model's own
            `config.max_new_tokens`, where the Grounder stops without a box. None leaves the
            limit to the Grounder.
        metrics: Prometheus series to update, or None.
        notify: called (from any thread) when new work arrives, to wake an idle worker.
    """

    def __init__(
        self,
        grounder: ChatGrounder,
        *,
        max_batch: int = 16,
        max_new_tokens: int | None = None,
        metrics: ChatMetrics | None = None,
        notify: Callable[[], None] | None = None,
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        if max_new_tokens is not None and max_new_tokens < 1:
            raise ValueError(f"max_new_tokens must be >= 1 or None, got {max_new_tokens}")
        self._pos_id: int | None = getattr(getattr(grounder, "tokenizer", None), "pos_id", None)
        if max_new_tokens is not None and self._pos_id is None:
            raise ValueError("max_new_tokens needs a grounder whose tokenizer has a <pos> id")
        self.grounder = grounder
        self.max_batch = max_batch
        self.max_new_tokens = max_new_tokens
        self.metrics = metrics
        self.notify = notify
        self._lock = threading.Lock()
        self._pending: deque[_Job] = deque()  # submitted, not yet prefilled
        self._live: list[_Job] = []  # prefilled and decoding (worker thread only)
        self._jobs: dict[Hashable, _Job] = {}  # every job not yet finished, by request id

    # --- event-loop side ---------------------------------------------------------------------

    def submit(self, prepared: Any, request_id: Hashable) -> GenerationStream:
        """Queue a prepared VQA input; iterate the result for its `StepEvent`s.

        `request_id` is any hashable key unique among running generations: chat scopes the
        client's id to its session with `(session id, request_id)`. Must be called from the
        event loop that consumes the stream. Raises ValueError when the key is already running.
        """
        stream = GenerationStream(request_id, asyncio.get_running_loop())
        job = _Job(request_id, prepared, stream, queued_at=stream.queued_at)
        with self._lock:
            if request_id in self._jobs:
                raise ValueError(f"request_id {request_id!r} is already running")
            self._jobs[request_id] = job
            self._pending.append(job)
        if self.notify is not None:
            self.notify()
        return stream

    def cancel(self, request_id: Hashable) -> bool:
        """Stop a generation before its next step; its stream ends with `cancelled` set.

        Returns False when no such generation is running (finished already, or unknown).
        """
        with self._lock:
            job = self._jobs.pop(request_id, None)
            if job is None:
                return False
            job.cancelled = True
            if job in self._pending:  # never prefilled: nothing for the worker to free
                self._pending.remove(job)
        job.stream.cancelled = True
        job.stream._post(_END)
        self._count("cancelled")
        return True

    @property
    def active(self) -> int:
        """Generations queued or decoding."""
        with self._lock:
            return len(self._jobs)

    # --- worker-thread side (InferenceWorker stepper protocol) -------------------------------

    def has_work(self) -> bool:
        """Whether `run_step` has something to prefill or decode."""
        with self._lock:
            return bool(self._pending or self._live)

    def run_step(self) -> None:
        """Admit and prefill waiting requests, then advance every live generation by one token."""
        with self._lock:
            self._live = [job for job in self._live if not job.cancelled]  # leave between steps
            room = self.max_batch - len(self._live)
            admitted = [self._pending.popleft() for _ in range(min(room, len(self._pending)))]
        if admitted:
            self._live.extend(self._prefill(admitted))  # join between steps
        live = self._live
        if not live:
            return
        if self.metrics is not None:
            self.metrics.step_batch_size.observe(len(live))
        events = self._step(live)
        if events is None:
            for job in live:
                self._fail(job, "decoding step")
            self._live = []
            return
        self._live = [
            job for job, event in zip(live, events, strict=True) if not self._deliver(job, event)
        ]

    # --- internals ---------------------------------------------------------------------------

    def _prefill(self, jobs: list[_Job]) -> list[_Job]:
        """Batched `Grounder.start`; on failure each job alone, so a bad input fails only itself.

        The retry is sound: `start` builds new Generations and changes nothing it was given.
        """
        try:
            generations = self.grounder.start([job.prepared for job in jobs])
            if len(generations) != len(jobs):
                raise RuntimeError(f"start returned {len(generations)} for {len(jobs)} inputs")
        except Exception:
            if len(jobs) == 1:
                logger.exception("prefill of chat generation %s failed", jobs[0].request_id)
                self._fail(jobs[0], "prefill")
                return []
            logger.warning("batched prefill of %d failed; retrying one by one", len(jobs))
            return [started for job in jobs for started in self._prefill([job])]
        for job, generation in zip(jobs, generations, strict=True):
            job.generation = generation
        return [job for job in jobs if not job.cancelled]

    def _step(self, live: list[_Job]) -> list[StepEvent] | None:
        """One batched `Grounder.step`; None when it raised.

        Unlike a prefill, a failed step is not retried one by one: `Grounder.step` advances each
        generation's bookkeeping (the token fed, the streamed text) before its forward pass, so
        a retry would feed that token twice. Nothing request-specific is left to fail in a step
        (inputs are checked by `prepare` and `start`), so a raising step is a model-wide fault
        and fails the generations in it; the engine goes on with the next requests.
        """
        try:
            events = list(self.grounder.step([job.generation for job in live]))
            if len(events) != len(live):
                raise RuntimeError(f"step returned {len(events)} events for {len(live)} inputs")
        except Exception:
            ids = ", ".join(str(job.request_id) for job in live)
            logger.exception("decoding step of %d generations failed (%s)", len(live), ids)
            return None
        return events

    def _deliver(self, job: _Job, event: StepEvent) -> bool:
        """Send one step's event to its session; True when the generation has finished."""
        if job.cancelled:
            return True
        job.tokens += 1
        if self.metrics is not None:
            self.metrics.tokens.inc()
            if job.tokens == 1:
                self.metrics.ttft.observe(time.perf_counter() - job.queued_at)
        if not event.done and job.tokens == self.max_new_tokens:
            # The one place the engine writes into a Generation: its next input becomes <pos>,
            # and the Grounder's usual <pos> + 3D Query step then decodes the box and finishes.
            job.generation.pending = self._pos_id
        if event.done and not self._finish(job, "completed"):
            return True  # cancelled while this step ran: its stream has already ended
        job.stream._post(event)
        return event.done

    def _fail(self, job: _Job, stage: str) -> None:
        if self._finish(job, "failed"):
            job.stream._post(GenerationError(f"the model failed during {stage}"))

    def _finish(self, job: _Job, status: str) -> bool:
        """Retire a job that was not cancelled; False when `cancel` got to it first."""
        with self._lock:
            if job.cancelled:
                return False
            del self._jobs[job.request_id]
        self._count(status)
        return True

    def _count(self, status: str) -> None:
        if self.metrics is not None:
            self.metrics.generations.labels(status=status).inc()
