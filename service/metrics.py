"""Prometheus metrics of one app (DESIGN section 4: queue depth, queue wait, batch size histogram,
stage latencies, errors by status).

Each ``create_app`` owns a ``Metrics`` with its own ``CollectorRegistry`` so that many apps can
live in one process (tests). Other modules register their own series on ``metrics.registry``
(the chat engine adds its session, token and time-to-first-token metrics there).
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

__all__ = ["CONTENT_TYPE_LATEST", "LATENCY_BUCKETS", "Metrics"]

LATENCY_BUCKETS = (
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
)  # seconds
BATCH_SIZE_BUCKETS = (1, 2, 4, 8, 16, 32, 64)
STAGES = ("decode", "preprocess", "model", "postprocess", "total")  # queue: llmi3d_queue_wait


class Metrics:
    """The service's series, prefixed ``llmi3d_``."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        self.queue_depth = Gauge(
            "llmi3d_queue_depth",
            "Requests accepted and not yet running (incl. decoding)",
            registry=r,
        )
        self.inflight = Gauge(
            "llmi3d_inflight_requests",
            "POST /ground requests being handled (read, decoded, queued or running)",
            registry=r,
        )
        self.queue_wait = Histogram(
            "llmi3d_queue_wait_seconds",
            "Time from submission to the start of its batch",
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.batch_size = Histogram(
            "llmi3d_batch_size",
            "Items per model forward pass",
            buckets=BATCH_SIZE_BUCKETS,
            registry=r,
        )
        self.stage_latency = Histogram(
            "llmi3d_stage_seconds",
            "Latency of each stage of a request",
            ["stage"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.responses = Counter(
            "llmi3d_responses",
            "HTTP responses by route template and status",
            ["route", "status"],
            registry=r,
        )
        self.dropped = Counter(
            "llmi3d_dropped",
            "Accepted items dropped before running, by reason",
            ["reason"],
            registry=r,
        )
        self.batch_retries = Counter(
            "llmi3d_batch_retries",
            "Batches that raised and were re-run one item at a time",
            registry=r,
        )
        self.decoded_pixels = Gauge(
            "llmi3d_decoded_pixels",
            "Decoded image pixels held now (requests in flight + chat session images)",
            registry=r,
        )
        self.ready = Gauge(
            "llmi3d_ready", "1 when the model is loaded and not draining", registry=r
        )
        for stage in STAGES:  # expose every stage from the start, not only after first use
            self.stage_latency.labels(stage=stage)
        for reason in ("cancelled", "deadline"):
            self.dropped.labels(reason=reason)

    def observe_stage(self, stage: str, seconds: float) -> None:
        self.stage_latency.labels(stage=stage).observe(seconds)

    def observe_response(self, route: str, status: int) -> None:
        self.responses.labels(route=route, status=str(status)).inc()

    def render(self) -> bytes:
        """The text exposition format, for ``GET /metrics``."""
        return generate_latest(self.registry)
