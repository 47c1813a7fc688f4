"""The inference worker: one thread per process owns the model (DESIGN section 6).

The thread runs, under ``torch.inference_mode()``::

    loop:  batch = batcher.next_batch()      # grounding requests (every transport)
           batcher.run_batch(batch)          # one Grounder.ground(...) forward per batch
           for stepper in steppers:          # the chat engine: every generation (chat, VQA)
               stepper.run_step()

so grounding batches and chat decoding steps interleave: while a chat stepper has work the
worker does not wait for a ground batch to fill, and a ready ground batch never waits for a
whole chat answer, only for one step. Results go back to the event loop through
``loop.call_soon_threadsafe``. ``drain`` stops intake, finishes what was accepted, then stops.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from service.batcher import Batcher, Outcome, Slot, WorkItem, shutting_down
from service.clock import Clock
from service.metrics import Metrics
from service.settings import Settings

if TYPE_CHECKING:
    from model.network.inputs import PreparedInput
    from model.pipeline.grounder import Grounder

logger = logging.getLogger(__name__)

IDLE_POLL_S = 0.1  # how often an idle worker re-checks for shutdown and steppers


class Stepper(Protocol):
    """Work that advances one small step at a time on the worker thread (the chat engine)."""

    def has_work(self) -> bool: ...

    def run_step(self) -> None: ...


class InferenceWorker:
    """Owns ``grounder`` on a dedicated thread; the event loop talks to it through futures."""

    def __init__(
        self, grounder: Grounder, settings: Settings, metrics: Metrics, clock: Clock | None = None
    ) -> None:
        self.grounder = grounder
        self.settings = settings
        self.metrics = metrics
        self.clock = clock or Clock()
        self.batcher = Batcher(
            self._predict,
            max_batch_size=settings.max_batch_size,
            max_wait_s=settings.max_wait_s,
            max_queue=settings.max_queue,
            metrics=metrics,
            clock=self.clock,
        )
        self._steppers: list[Stepper] = []
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread: threading.Thread | None = None
        self.thread_id: int | None = None

    # ---- lifecycle ----

    def start(self, warmup: bool = True) -> None:
        """Start the thread; ``wait_ready`` returns once it has run its warm-up forward."""
        if self._thread is not None:
            raise RuntimeError("the worker was already started")
        self._thread = threading.Thread(
            target=self._run, args=(warmup,), name="llmi3d-inference", daemon=True
        )
        self._thread.start()

    def wait_ready(self, timeout: float | None = None) -> bool:
        return self._ready.wait(timeout)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def drain(self, timeout: float) -> bool:
        """Refuse new work, finish what was accepted within ``timeout`` s, stop the thread.

        True if everything finished; False if the timeout cut work short (those requests get a
        503, not silence).
        """
        self.batcher.close()
        self._stop.set()
        self.batcher.wake()
        if self._thread is None:
            self.batcher.stop()
            return True
        self._thread.join(timeout)
        finished = not self._thread.is_alive()
        if not finished:
            logger.error("drain timed out after %.1f s; failing what is still queued", timeout)
        self.batcher.stop()
        return finished

    # ---- intake (event loop) ----

    def check_capacity(self) -> Slot:
        """Reserve a queue slot before decoding anything (503 + Retry-After when full)."""
        return self.batcher.reserve()

    def submit(
        self,
        kind: str,
        prepared: Any,
        deadline: float,
        is_cancelled: Callable[[], bool] = lambda: False,
        *,
        slot: Slot | None = None,
        request_id: str = "",
    ) -> asyncio.Future[Outcome]:
        """Queue one prepared input; the future resolves with its ``Outcome`` or an error.

        ``deadline`` is a value of ``self.clock``. Without ``slot`` one is reserved here.
        Must be called from the event loop that awaits the future.
        """
        loop = asyncio.get_running_loop()
        future: asyncio.Future[Outcome] = loop.create_future()

        def deliver(error: BaseException | None, outcome: Outcome | None) -> None:
            with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits any more
                loop.call_soon_threadsafe(_resolve, future, error, outcome)

        slot = slot or self.check_capacity()
        item = WorkItem(
            payload=prepared,
            deliver=deliver,
            deadline=deadline,
            is_cancelled=is_cancelled,
            kind=kind,
            request_id=request_id,
        )
        slot.submit(item)
        return future

    def submit_ground(
        self,
        prepared: PreparedInput,
        deadline: float,
        is_cancelled: Callable[[], bool] = lambda: False,
        *,
        slot: Slot | None = None,
        request_id: str = "",
    ) -> asyncio.Future[Outcome]:
        """Grounding: ``Outcome.value`` is a ``Box3DPrediction``."""
        return self.submit(
            "ground", prepared, deadline, is_cancelled, slot=slot, request_id=request_id
        )

    # ---- chat steppers ----

    def attach(self, stepper: Stepper) -> None:
        """Run ``stepper.run_step()`` on the worker thread whenever it ``has_work()``."""
        self._steppers.append(stepper)
        self.wake()

    def detach(self, stepper: Stepper) -> None:
        if stepper in self._steppers:
            self._steppers.remove(stepper)

    def wake(self) -> None:
        """Tell an idle worker that a stepper has new work."""
        self.batcher.wake()

    # ---- the thread ----

    def _predict(self, kind: str, batch: list[Any]) -> Sequence[Any]:
        # Generations (chat and /ground task "vqa") are the chat engine's, a stepper below.
        if kind == "ground":
            return self.grounder.ground(batch)
        raise ValueError(f"unknown work kind {kind!r}")

    def _stepper_work(self) -> list[Stepper]:
        busy = []
        for stepper in list(self._steppers):
            try:
                if stepper.has_work():
                    busy.append(stepper)
            except Exception:
                logger.exception("stepper.has_work() raised")
        return busy

    def _run(self, warmup: bool) -> None:
        import torch  # here, not on import: the routes import this module without the model

        self.thread_id = threading.get_ident()
        if self.settings.threads > 0:
            torch.set_num_threads(self.settings.threads)
        with torch.inference_mode():
            if warmup:
                self._warmup()
            self._ready.set()
            while True:
                busy = self._stepper_work()
                batch = self.batcher.next_batch(timeout=0.0 if busy else IDLE_POLL_S)
                if batch:
                    self.batcher.run_batch(batch)
                for stepper in busy or self._stepper_work():
                    try:
                        stepper.run_step()
                    except Exception:
                        logger.exception("stepper.run_step() raised")
                if self._stop.is_set() and self.batcher.pending() == 0 and not self._stepper_work():
                    break
        logger.info("inference worker stopped")

    def _warmup(self) -> None:
        """One forward before reporting ready, so the first client does not pay for it."""
        from model.geometry import default_intrinsics
        from model.pipeline.processor import GroundingInput

        started = time.perf_counter()
        try:
            image = np.zeros((64, 64, 3), dtype=np.uint8)  # (H, W, 3)
            K = default_intrinsics(64, 64).numpy()  # (3, 3)
            item = self.grounder.prepare(GroundingInput(image=image, K=K, text="warm-up"))
            self.grounder.ground([item])
        except Exception:
            logger.exception("warm-up forward failed; serving anyway")
        logger.info("warm-up forward took %.0f ms", 1000 * (time.perf_counter() - started))


def _resolve(
    future: asyncio.Future[Outcome], error: BaseException | None, outcome: Outcome | None
) -> None:
    if future.done():  # the awaiting request timed out or went away
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(outcome)  # type: ignore[arg-type]


__all__ = ["InferenceWorker", "Outcome", "Stepper", "shutting_down"]
