"""The request batcher (DESIGN section 6), after LitServe's loop: batch -> predict -> unbatch.

A bounded queue feeds one consumer thread (``service.worker.InferenceWorker``):

- A request first *reserves* a slot (``reserve``), before its image is decoded, so a full queue
  is refused cheaply and decoding can never overshoot ``max_queue``. The slot then ``submit``s
  the prepared item, or is released if preparation fails.
- A batch closes when it holds ``max_batch_size`` items, when ``max_wait_s`` has passed since its
  *first* item was submitted, or as soon as no reserved request is still being decoded: an idle
  server adds no wait, a busy one collects what is already on its way.
- Before running, items whose client has gone are dropped and items past their deadline get a
  504. If a batch raises, its items are re-run one at a time so a bad item fails only itself.
  ``predict`` must return one output per input; anything else is an error.

Everything here is thread-safe; callbacks (``WorkItem.deliver``) run on the consumer thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from service.errors import ProblemError
from service.metrics import Metrics

logger = logging.getLogger(__name__)

# predict(kind, payloads) -> one output per payload, same order
PredictFn = Callable[[str, list[Any]], Sequence[Any]]
DeliverFn = Callable[[BaseException | None, "Outcome | None"], None]


@dataclass(frozen=True)
class Outcome:
    """One item's result and how it was produced."""

    value: Any
    queue_s: float  # submission -> start of its batch
    model_s: float  # the batch's predict call
    batch_size: int


@dataclass(eq=False)
class WorkItem:
    payload: Any
    deliver: DeliverFn  # called exactly once, on the consumer thread
    deadline: float  # on the batcher's clock (time.monotonic)
    is_cancelled: Callable[[], bool] = lambda: False
    kind: str = "ground"  # items of one kind share a batch
    request_id: str = ""
    submitted_at: float = field(default=0.0)


def client_closed() -> ProblemError:
    # nginx's 499: nobody will read it, but it resolves the waiting future and the metrics say why
    return ProblemError(499, "Client Closed Request", "the client disconnected before its turn")


def deadline_passed() -> ProblemError:
    return ProblemError(504, detail="the request's deadline passed before the model got to it")


def shutting_down() -> ProblemError:
    return ProblemError(503, detail="the server is shutting down", headers={"Retry-After": "5"})


class Slot:
    """A reserved place in the queue, held while the request is read and decoded."""

    def __init__(self, batcher: Batcher) -> None:
        self._batcher = batcher
        self._open = True

    def submit(self, item: WorkItem) -> None:
        if not self._open:
            raise RuntimeError("this slot was already used or released")
        self._open = False
        self._batcher._submit(item)

    def release(self) -> None:
        if self._open:
            self._open = False
            self._batcher._release()

    def __enter__(self) -> Slot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class Batcher:
    def __init__(
        self,
        predict: PredictFn,
        *,
        max_batch_size: int,
        max_wait_s: float,
        max_queue: int,
        metrics: Metrics | None = None,
        clock: Callable[[], float] = time.monotonic,
        retry_after_s: int = 1,
    ) -> None:
        if max_batch_size < 1 or max_queue < 1 or max_wait_s < 0:
            raise ValueError(
                f"need max_batch_size >= 1, max_queue >= 1, max_wait_s >= 0; got "
                f"{max_batch_size}, {max_queue}, {max_wait_s}"
            )
        self.predict = predict
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_s
        self.max_queue = max_queue
        self.metrics = metrics
        self.clock = clock
        self.retry_after_s = retry_after_s
        self._cond = threading.Condition()
        self._queue: list[WorkItem] = []
        self._reserved = 0  # slots handed out and not yet submitted or released
        self._running = 0  # items in the batch being predicted
        self._closed = False
        self._stopped = False  # no consumer any more: late submissions fail at once
        self._woken = False

    # ---- producer side (event loop threads) ----

    def reserve(self) -> Slot:
        """A slot, or 503 + Retry-After when the queue is full or the batcher is draining."""
        with self._cond:
            if self._closed:
                raise shutting_down()
            if len(self._queue) + self._reserved >= self.max_queue:
                raise ProblemError(
                    503,
                    detail=f"the request queue is full ({self.max_queue}); retry shortly",
                    headers={"Retry-After": str(self.retry_after_s)},
                )
            self._reserved += 1
            self._publish_depth()
        return Slot(self)

    def _submit(self, item: WorkItem) -> None:
        # A reserved slot was accepted before any close(): it is queued even while draining.
        with self._cond:
            self._reserved -= 1
            item.submitted_at = self.clock()
            stopped = self._stopped
            if not stopped:
                self._queue.append(item)
            self._publish_depth()
            self._cond.notify_all()
        if stopped:
            _deliver(item, shutting_down(), None)

    def _release(self) -> None:
        with self._cond:
            self._reserved -= 1
            self._publish_depth()
            self._cond.notify_all()

    def close(self) -> None:
        """Refuse new reservations; what is reserved or queued still runs."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def stop(self) -> None:
        """The consumer is gone: fail what is queued and whatever is submitted later."""
        with self._cond:
            self._closed = self._stopped = True
        self.fail_pending(shutting_down())

    def wake(self) -> None:
        """Make a waiting ``next_batch`` return early (other work for the consumer)."""
        with self._cond:
            self._woken = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def pending(self) -> int:
        """Reserved + queued + running items: zero means nothing accepted is unfinished."""
        with self._cond:
            return self._reserved + len(self._queue) + self._running

    def _publish_depth(self) -> None:
        if self.metrics is not None:
            self.metrics.queue_depth.set(len(self._queue) + self._reserved)

    # ---- consumer side (the worker thread) ----

    def _ready(self, now: float) -> bool:
        first = self._queue[0]
        same_kind = sum(1 for item in self._queue if item.kind == first.kind)
        return (
            same_kind >= self.max_batch_size
            or now >= first.submitted_at + self.max_wait_s
            or self._reserved == 0
        )

    def next_batch(self, timeout: float) -> list[WorkItem]:
        """Wait up to ``timeout`` s for a ready batch; [] on timeout or ``wake()``.

        The returned items (one kind, submission order) count as running until ``run_batch``.
        """
        end = self.clock() + timeout
        with self._cond:
            while True:
                now = self.clock()
                if self._queue and self._ready(now):
                    break
                if self._woken or now >= end:
                    self._woken = False
                    return []
                wait = end - now
                if self._queue:  # not ready: wake again when the first item's wait is over
                    wait = min(wait, self._queue[0].submitted_at + self.max_wait_s - now)
                self._cond.wait(max(wait, 0.0))
            self._woken = False
            kind = self._queue[0].kind
            batch = [item for item in self._queue if item.kind == kind][: self.max_batch_size]
            taken = set(map(id, batch))
            self._queue = [item for item in self._queue if id(item) not in taken]
            self._running = len(batch)
            self._publish_depth()
            return batch

    def run_batch(self, batch: list[WorkItem]) -> None:
        """Drop gone/expired items, predict the rest, deliver every item exactly once."""
        try:
            now = self.clock()
            live = []
            for item in batch:
                if now > item.deadline:
                    self._drop(item, "deadline", deadline_passed())
                elif _cancelled(item):
                    self._drop(item, "cancelled", client_closed())
                else:
                    live.append(item)
            if not live:
                return
            if self.metrics is not None:
                for item in live:
                    self.metrics.queue_wait.observe(now - item.submitted_at)
            try:
                self._predict_and_deliver(live, now)
            except Exception as exc:
                if len(live) == 1:
                    logger.exception("item failed [request_id=%s]", live[0].request_id)
                    _deliver(live[0], exc, None)
                    return
                logger.exception(
                    "batch of %d failed; re-running its items one at a time", len(live)
                )
                if self.metrics is not None:
                    self.metrics.batch_retries.inc()
                for item in live:
                    try:
                        self._predict_and_deliver([item], now)
                    except Exception as exc:
                        logger.exception("item failed [request_id=%s]", item.request_id)
                        _deliver(item, exc, None)
        finally:
            with self._cond:
                self._running = 0
                self._cond.notify_all()

    def _predict_and_deliver(self, items: list[WorkItem], batch_start: float) -> None:
        started = self.clock()
        outputs = self.predict(items[0].kind, [item.payload for item in items])
        if len(outputs) != len(items):
            raise RuntimeError(f"predict returned {len(outputs)} outputs for {len(items)} inputs")
        model_s = self.clock() - started
        if self.metrics is not None:
            self.metrics.batch_size.observe(len(items))
            self.metrics.observe_stage("model", model_s)
        for item, output in zip(items, outputs, strict=True):
            outcome = Outcome(output, batch_start - item.submitted_at, model_s, len(items))
            _deliver(item, None, outcome)

    def _drop(self, item: WorkItem, reason: str, error: ProblemError) -> None:
        if self.metrics is not None:
            self.metrics.dropped.labels(reason=reason).inc()
        _deliver(item, error, None)

    def fail_pending(self, error: ProblemError) -> int:
        """Deliver ``error`` to every queued item (drain timeout); returns how many."""
        with self._cond:
            queued, self._queue = self._queue, []
            self._publish_depth()
        for item in queued:
            _deliver(item, error, None)
        return len(queued)


def _cancelled(item: WorkItem) -> bool:
    try:
        return bool(item.is_cancelled())
    except Exception:
        logger.exception("is_cancelled raised [request_id=%s]", item.request_id)
        return False


def _deliver(item: WorkItem, error: BaseException | None, outcome: Outcome | None) -> None:
    try:
        item.deliver(error, outcome)
    except Exception:  # a broken callback must not take the consumer thread down
        logger.exception("delivering a result failed [request_id=%s]", item.request_id)
