"""The batcher and the worker loop (DESIGN section 6) with fake predict functions: no model."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import threading
import time
from typing import Any

import pytest
from servicekit import tiny_settings

from service.batcher import Batcher, Outcome, WorkItem
from service.errors import ProblemError
from service.metrics import Metrics
from service.worker import InferenceWorker


class Results:
    """Collects what each item was delivered (error or outcome), thread-safely."""

    def __init__(self) -> None:
        self.by_payload: dict[Any, tuple[BaseException | None, Outcome | None]] = {}
        self.lock = threading.Lock()

    def deliver_for(self, payload: Any):
        def deliver(error: BaseException | None, outcome: Outcome | None) -> None:
            with self.lock:
                assert payload not in self.by_payload, "delivered twice"
                self.by_payload[payload] = (error, outcome)

        return deliver


def make_batcher(predict=None, **kwargs: Any) -> tuple[Batcher, list[list[Any]]]:
    calls: list[list[Any]] = []

    def default_predict(kind: str, payloads: list[Any]) -> list[Any]:
        calls.append(list(payloads))
        return [p * 10 for p in payloads]

    options = {"max_batch_size": 4, "max_wait_s": 0.05, "max_queue": 16, "metrics": Metrics()}
    options.update(kwargs)
    return Batcher(predict or default_predict, **options), calls


def submit(batcher: Batcher, results: Results, payload: Any, **item: Any) -> None:
    slot = batcher.reserve()
    deadline = item.pop("deadline", time.monotonic() + 60)
    slot.submit(WorkItem(payload, results.deliver_for(payload), deadline, **item))


def drain_all(batcher: Batcher) -> list[int]:
    sizes = []
    while batch := batcher.next_batch(timeout=0.0):
        sizes.append(len(batch))
        batcher.run_batch(batch)
    return sizes


def test_batch_closes_at_max_batch_size_and_unbatches_in_order() -> None:
    batcher, calls = make_batcher(max_batch_size=2)
    results = Results()
    for payload in range(5):
        submit(batcher, results, payload)
    assert drain_all(batcher) == [2, 2, 1]
    assert calls == [[0, 1], [2, 3], [4]]
    for payload in range(5):
        error, outcome = results.by_payload[payload]
        assert error is None and outcome is not None
        assert outcome.value == payload * 10  # each item got its own output back
    assert results.by_payload[4][1].batch_size == 1


class FakeClock:
    """The batcher's clock, moved by the test: no wall-time windows."""

    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_wait_starts_at_first_item_while_more_are_on_their_way() -> None:
    clock = FakeClock()
    batcher, _ = make_batcher(max_wait_s=0.2, clock=clock)
    results = Results()
    pending = batcher.reserve()  # a request still being decoded: worth waiting for
    clock.now += 5.0  # time before the first item does not count
    submit(batcher, results, 1)
    clock.now += 0.19
    assert batcher.next_batch(timeout=0.0) == []  # 0.19 s after the first item: still waiting
    clock.now += 0.01
    batch = batcher.next_batch(timeout=0.0)  # max_wait_s after the first item: it closes
    assert [item.payload for item in batch] == [1]
    pending.release()


def test_idle_server_adds_no_wait() -> None:
    clock = FakeClock()
    batcher, _ = make_batcher(max_wait_s=2.0, clock=clock)
    results = Results()
    submit(batcher, results, 1)  # nothing else reserved: the batch closes at once
    batch = batcher.next_batch(timeout=0.0)  # no time has passed on the clock
    assert [item.payload for item in batch] == [1]


def test_reserved_item_that_arrives_in_time_joins_the_batch() -> None:
    clock = FakeClock()
    batcher, _ = make_batcher(max_wait_s=1.0, clock=clock)
    results = Results()
    late = batcher.reserve()
    submit(batcher, results, 1)
    clock.now += 0.5
    assert batcher.next_batch(timeout=0.0) == []  # waiting for the reserved one
    late.submit(WorkItem(2, results.deliver_for(2), clock.now + 60))
    batch = batcher.next_batch(timeout=0.0)  # nothing else on its way: closes now
    assert [item.payload for item in batch] == [1, 2]


def test_reserved_item_that_arrives_too_late_waits_for_the_next_batch() -> None:
    clock = FakeClock()
    batcher, _ = make_batcher(max_wait_s=1.0, clock=clock)
    results = Results()
    late = batcher.reserve()
    submit(batcher, results, 1)
    clock.now += 1.0
    assert [item.payload for item in batcher.next_batch(timeout=0.0)] == [1]
    late.submit(WorkItem(2, results.deliver_for(2), clock.now + 60))
    assert [item.payload for item in batcher.next_batch(timeout=0.0)] == [2]


def test_full_queue_is_refused_with_retry_after_and_frees_on_release() -> None:
    batcher, _ = make_batcher(max_queue=2)
    first, second = batcher.reserve(), batcher.reserve()
    with pytest.raises(ProblemError) as info:
        batcher.reserve()
    assert info.value.status == 503
    assert int(info.value.headers["Retry-After"]) >= 1
    first.release()
    third = batcher.reserve()  # the released slot is free again
    second.release()
    third.release()
    assert batcher.pending() == 0


def test_slot_released_when_preparation_fails() -> None:
    batcher, _ = make_batcher(max_queue=1)
    with pytest.raises(ValueError), batcher.reserve():
        raise ValueError("undecodable image")
    batcher.reserve().release()  # capacity came back


def test_expired_and_cancelled_items_are_dropped_before_running() -> None:
    metrics = Metrics()
    batcher, calls = make_batcher(metrics=metrics)
    results = Results()
    submit(batcher, results, 1)
    submit(batcher, results, 2, deadline=time.monotonic() - 1)
    submit(batcher, results, 3, is_cancelled=lambda: True)
    drain_all(batcher)
    assert calls == [[1]]
    assert results.by_payload[2][0].status == 504
    assert results.by_payload[3][0].status == 499
    registry = metrics.registry
    assert registry.get_sample_value("llmi3d_dropped_total", {"reason": "deadline"}) == 1
    assert registry.get_sample_value("llmi3d_dropped_total", {"reason": "cancelled"}) == 1


def test_a_bad_item_fails_only_itself() -> None:
    metrics = Metrics()

    def predict(kind: str, payloads: list[Any]) -> list[Any]:
        if "bad" in payloads:
            raise RuntimeError("model blew up")
        return [f"ok:{p}" for p in payloads]

    batcher, _ = make_batcher(predict, metrics=metrics)
    results = Results()
    for payload in ("a", "bad", "b"):
        submit(batcher, results, payload)
    assert drain_all(batcher) == [3]
    assert results.by_payload["a"][1].value == "ok:a"
    assert results.by_payload["b"][1].value == "ok:b"
    assert isinstance(results.by_payload["bad"][0], RuntimeError)
    assert metrics.registry.get_sample_value("llmi3d_batch_retries_total") == 1


def test_wrong_number_of_outputs_is_an_error_not_a_misdelivery() -> None:
    batcher, _ = make_batcher(lambda kind, payloads: payloads[:1])
    results = Results()
    submit(batcher, results, "x")
    submit(batcher, results, "y")
    drain_all(batcher)
    # Re-run singly, each gets its own output: nothing is shifted onto the wrong item.
    assert results.by_payload["x"][1].value == "x"
    assert results.by_payload["y"][1].value == "y"

    broken, _ = make_batcher(lambda kind, payloads: [])
    submit(broken, results, "z")
    drain_all(broken)
    assert isinstance(results.by_payload["z"][0], RuntimeError)


def test_kinds_never_share_a_batch() -> None:
    batcher, _ = make_batcher()
    seen: list[list[str]] = []
    batcher.predict = lambda kind, payloads: (seen.append([kind, *payloads]), payloads)[1]
    results = Results()
    submit(batcher, results, "g1")
    submit(batcher, results, "v1", kind="vqa")
    submit(batcher, results, "g2")
    drain_all(batcher)
    assert seen == [["ground", "g1", "g2"], ["vqa", "v1"]]


def test_close_refuses_new_work_but_runs_what_was_accepted() -> None:
    batcher, calls = make_batcher()
    results = Results()
    accepted = batcher.reserve()
    batcher.close()
    with pytest.raises(ProblemError) as info:
        batcher.reserve()
    assert info.value.status == 503
    accepted.submit(WorkItem("late", results.deliver_for("late"), time.monotonic() + 60))
    drain_all(batcher)
    assert calls == [["late"]]


def test_constructor_rejects_bad_limits() -> None:
    with pytest.raises(ValueError, match="max_batch_size"):
        Batcher(lambda k, p: p, max_batch_size=0, max_wait_s=0, max_queue=1)


# ---- the worker thread -------------------------------------------------------------------


class FakeGrounder:
    """ground() doubles the payload; remembers the thread and batch sizes."""

    name = "fake"

    def __init__(self, delay: float = 0.0) -> None:
        self.delay = delay
        self.threads: set[int] = set()
        self.batches: list[int] = []

    def prepare(self, item: Any) -> Any:
        return item

    def ground(self, batch: list[Any]) -> list[Any]:
        self.threads.add(threading.get_ident())
        time.sleep(self.delay)
        self.batches.append(len(batch))
        return [2 * x for x in batch]


class CountingStepper:
    def __init__(self, steps: int) -> None:
        self.left = steps
        self.threads: set[int] = set()

    def has_work(self) -> bool:
        return self.left > 0

    def run_step(self) -> None:
        self.threads.add(threading.get_ident())
        self.left -= 1


@pytest.mark.anyio
async def test_worker_interleaves_ground_batches_and_chat_steps() -> None:
    grounder = FakeGrounder(delay=0.01)
    worker = InferenceWorker(grounder, tiny_settings(max_batch_size=4), Metrics())  # type: ignore[arg-type]
    worker.start(warmup=False)
    await asyncio.to_thread(worker.wait_ready, 10)
    stepper = CountingStepper(steps=50)
    worker.attach(stepper)
    deadline = time.monotonic() + 30
    futures = [worker.submit_ground(i, deadline) for i in range(12)]
    outcomes = await asyncio.gather(*futures)
    assert [o.value for o in outcomes] == [2 * i for i in range(12)]
    # Ground batches finished while the stepper still had work: they were not starved.
    assert stepper.left > 0 or len(grounder.batches) >= 3
    end = time.monotonic() + 10
    while stepper.left and time.monotonic() < end:
        await asyncio.sleep(0.01)
    assert stepper.left == 0
    assert stepper.threads == grounder.threads == {worker.thread_id}  # one thread owns the model
    assert await asyncio.to_thread(worker.drain, 5)


@pytest.mark.anyio
async def test_worker_drain_finishes_accepted_work_then_refuses() -> None:
    grounder = FakeGrounder(delay=0.05)
    worker = InferenceWorker(grounder, tiny_settings(max_batch_size=1), Metrics())  # type: ignore[arg-type]
    worker.start(warmup=False)
    futures = [worker.submit_ground(i, time.monotonic() + 30) for i in range(5)]
    finished = await asyncio.to_thread(worker.drain, 10)
    assert finished
    assert [(await f).value for f in futures] == [0, 2, 4, 6, 8]
    with pytest.raises(ProblemError) as info:
        worker.check_capacity()
    assert info.value.status == 503
    assert not worker.alive


@pytest.mark.anyio
async def test_worker_drain_timeout_fails_the_rest_loudly() -> None:
    grounder = FakeGrounder(delay=0.3)
    worker = InferenceWorker(grounder, tiny_settings(max_batch_size=1), Metrics())  # type: ignore[arg-type]
    worker.start(warmup=False)
    futures = [worker.submit_ground(i, time.monotonic() + 30) for i in range(6)]
    finished = await asyncio.to_thread(worker.drain, 0.1)
    assert not finished
    results = await asyncio.gather(*futures, return_exceptions=True)
    failed = [r for r in results if isinstance(r, ProblemError)]
    assert failed and all(r.status == 503 for r in failed)  # told, not silently lost
    assert len(failed) + sum(isinstance(r, Outcome) for r in results) == 6


# ---- through the real server -------------------------------------------------------------


def test_64_simultaneous_requests_are_batched_and_each_gets_its_own_answer(
    kitti_png, tiny_grounder
):
    import cv2
    import httpx
    import numpy as np
    from servicekit import KITTI_K, data_url, metric_samples, serve

    from model.pipeline.processor import GroundingInput

    texts = [f"object number {i}" for i in range(64)]
    image = data_url(kitti_png)
    with serve(tiny_settings(max_batch_size=8, max_wait_ms=50), grounder=tiny_grounder) as live:

        async def main() -> list[httpx.Response]:
            async with live.async_client() as client:
                return await asyncio.gather(
                    *[
                        client.post(
                            "/ground",
                            json={"image": image, "camera": KITTI_K, "prompt": {"text": t}},
                        )
                        for t in texts
                    ]
                )

        responses = asyncio.run(main())
        metrics_text = httpx.get(f"{live.url}/metrics").text
    assert [r.status_code for r in responses] == [200] * 64
    sizes = [r.json()["batch_size"] for r in responses]
    assert max(sizes) > 1 and max(sizes) <= 8
    histogram = metric_samples(metrics_text, "llmi3d_batch_size_bucket")
    assert histogram['{le="1.0"}'] < histogram['{le="8.0"}']  # some batches held more than one

    bgr = cv2.imdecode(np.frombuffer(kitti_png, np.uint8), cv2.IMREAD_COLOR)
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    K = np.array([[KITTI_K["fx"], 0, KITTI_K["cx"]], [0, KITTI_K["fy"], KITTI_K["cy"]], [0, 0, 1]])
    prepared = [tiny_grounder.prepare(GroundingInput(image=rgb, K=K, text=t)) for t in texts]
    expected = [p for i in range(0, 64, 8) for p in tiny_grounder.ground(prepared[i : i + 8])]
    for response, text, ref in zip(responses, texts, expected, strict=True):
        (det,) = response.json()["detections"]
        assert det["label"] == text
        np.testing.assert_allclose(det["box_3d"]["center"], ref.center, atol=1e-4)
    assert len({tuple(r.json()["detections"][0]["box_3d"]["center"]) for r in responses}) > 1


def test_queue_overflow_is_503_with_retry_after(kitti_png, tiny_grounder):
    """One request held in the model, seven more: two fit the queue (max_queue=2), five get
    503 + Retry-After at once, before they are decoded, and never reach the model."""
    import httpx
    from servicekit import SlowGrounder, assert_problem, data_url, serve, until

    gate = threading.Event()
    slow = SlowGrounder(tiny_grounder, ground_gate=gate)
    body = {"image": data_url(kitti_png), "prompt": {"text": "car"}}
    settings = tiny_settings(max_batch_size=1, max_queue=2, max_wait_ms=0)
    with serve(settings, grounder=slow) as live:
        warm_up = len(slow.prepared)  # what the server prepared before any request

        async def main() -> list[httpx.Response]:
            async with live.async_client() as client:
                first = asyncio.create_task(client.post("/ground", json=body))
                await asyncio.to_thread(until, lambda: len(slow.entered) == 1, "one runs")
                rest = [asyncio.create_task(client.post("/ground", json=body)) for _ in range(7)]
                while sum(task.done() for task in rest) < 5:  # refused while the model is held
                    await asyncio.sleep(0.01)
                gate.set()
                return list(await asyncio.gather(first, *rest))

        responses = asyncio.run(main())
    statuses = sorted(r.status_code for r in responses)
    assert statuses == [200] * 3 + [503] * 5
    for r in responses:
        if r.status_code == 503:
            assert_problem(r, 503)
            assert int(r.headers["retry-after"]) >= 1
    assert len(slow.ran) == 3  # refused requests never reached the model
    assert len(slow.prepared) - warm_up == 3  # nor were they decoded and prepared (DESIGN 6)


def test_deadline_gives_504_and_the_expired_item_never_runs(kitti_png, tiny_grounder):
    """On a clock the test moves: "first" is held in the model, "second" waits in the queue;
    the deadline passes for both -> both 504, and the worker drops "second" unrun."""
    import httpx
    from servicekit import ManualClock, SlowGrounder, assert_problem, data_url, serve, until

    gate, clock = threading.Event(), ManualClock()
    slow = SlowGrounder(tiny_grounder, ground_gate=gate)
    settings = tiny_settings(max_batch_size=1, max_wait_ms=0, request_timeout_s=30)
    url = data_url(kitti_png)
    with serve(settings, grounder=slow, clock=clock) as live:

        async def main() -> list[httpx.Response]:
            async with live.async_client() as client:

                def post(text: str) -> asyncio.Task[httpx.Response]:
                    body = {"image": url, "prompt": {"text": text}}
                    return asyncio.create_task(client.post("/ground", json=body))

                first = post("first")
                await asyncio.to_thread(until, lambda: slow.entered == ["first"], "first runs")
                second = post("second")  # queued behind the held batch
                await asyncio.to_thread(until, lambda: clock.waiting() == 2, "both wait")
                clock.advance(31)  # past both deadlines
                responses = list(await asyncio.gather(first, second))
                gate.set()  # the model finishes "first"; the worker reaches "second"
                return responses

        first, second = asyncio.run(main())
    # the server has drained: every queued item was run or dropped
    assert_problem(first, 504)  # ran past its deadline
    assert_problem(second, 504)  # expired while queued
    assert slow.ran == ["first"]
    assert live.metric("llmi3d_dropped_total", reason="deadline") == 1


def test_deadline_twin_before_the_deadline_is_200(kitti_png, tiny_grounder):
    from servicekit import ManualClock, SlowGrounder, data_url, serve

    slow = SlowGrounder(tiny_grounder)
    settings = tiny_settings(request_timeout_s=5)
    with serve(settings, grounder=slow, clock=ManualClock()) as live, live.client() as client:
        r = client.post("/ground", json={"image": data_url(kitti_png), "prompt": {"text": "quick"}})
    assert r.status_code == 200  # the clock never reached the deadline
    assert slow.ran == ["quick"]


def test_disconnected_client_is_dropped_before_running(kitti_png, tiny_grounder):
    """ "busy" is held in the model; "gone" waits in the queue, then its client hangs up; once
    the model is free the worker drops "gone" unrun. Each step waits for the one before."""
    import httpx
    from servicekit import SlowGrounder, data_url, serve, until

    gate = threading.Event()
    slow = SlowGrounder(tiny_grounder, ground_gate=gate)
    url = data_url(kitti_png)
    settings = tiny_settings(max_batch_size=1, max_wait_ms=0)
    with serve(settings, grounder=slow) as live:
        connections = live.server.server_state.connections

        async def main() -> int:
            async with live.async_client() as client:

                def post(text: str) -> asyncio.Task[httpx.Response]:
                    body = {"image": url, "prompt": {"text": text}}
                    return asyncio.create_task(client.post("/ground", json=body))

                busy = post("busy")
                await asyncio.to_thread(until, lambda: slow.entered == ["busy"], "busy runs")
                gone = post("gone")
                depth = functools.partial(live.metric, "llmi3d_queue_depth")
                await asyncio.to_thread(until, lambda: depth() == 1, "gone is queued")
                gone.cancel()  # the client hangs up while its request waits
                with contextlib.suppress(asyncio.CancelledError):
                    await gone
                await asyncio.to_thread(until, lambda: len(connections) == 1, "its socket closed")
                gate.set()
                return (await busy).status_code

        assert asyncio.run(main()) == 200
    # the server has drained: the departed client's item was dropped, never run
    assert live.metric("llmi3d_dropped_total", reason="cancelled") == 1
    assert slow.ran == ["busy"]
