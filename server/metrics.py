"""Prometheus metrics of one server (its own registry, so that several servers can share a process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

# Latencies from 50 us to 10 s; batch sizes in powers of two.
LATENCY_BUCKETS = (
    5e-5,
    1e-4,
    2.5e-4,
    5e-4,
    1e-3,
    2.5e-3,
    5e-3,
    1e-2,
    2.5e-2,
    5e-2,
    0.1,
    0.25,
    0.5,
    1,
    2.5,
    10,
)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)


class Metrics:
    def __init__(self) -> None:
        self.registry = r = CollectorRegistry()
        self.requests = Counter(
            "pepnet_requests",
            "Requests answered, by door, route and status",
            ["door", "route", "status"],
            registry=r,
        )
        self.errors = Counter(
            "pepnet_errors",
            "Requests or stream windows refused, by reason",
            ["door", "route", "reason"],
            registry=r,
        )
        self.windows = Counter(
            "pepnet_windows", "Windows answered with a pose", ["door", "route"], registry=r
        )
        self.request_seconds = Histogram(
            "pepnet_request_seconds",
            "Request latency",
            ["door", "route"],
            buckets=LATENCY_BUCKETS,
            registry=r,
        )
        self.queue_seconds = Histogram(
            "pepnet_queue_seconds", "Time a window waits for its batch", buckets=LATENCY_BUCKETS, registry=r
        )
        self.compute_seconds = Histogram(
            "pepnet_compute_seconds", "onnxruntime time per batch", buckets=LATENCY_BUCKETS, registry=r
        )
        self.batch_size = Histogram(
            "pepnet_batch_size", "Windows per batch", buckets=BATCH_BUCKETS, registry=r
        )
        self.parses = Counter(
            "pepnet_body_parses",
            "Request bodies parsed, by where: loop (small), thread (big binary), process (big JSON)",
            ["where"],
            registry=r,
        )
        self.in_flight = Gauge("pepnet_in_flight", "Requests being answered, by door", ["door"], registry=r)
        self.queue_depth = Gauge("pepnet_queue_depth", "Windows waiting for a batch", registry=r)
        self.open_streams = Gauge("pepnet_open_streams", "Open StreamPoses calls", registry=r)
        self.stream_in_flight = Gauge(
            "pepnet_stream_windows_in_flight", "Stream windows read and not yet answered", registry=r
        )
        self.budget_used = Gauge(
            "pepnet_memory_budget_used_bytes", "Bytes of requests read and not yet answered", registry=r
        )
        self.ready = Gauge(
            "pepnet_ready", "1 when the model is loaded and warm and the server not draining", registry=r
        )

    def render(self) -> bytes:
        return generate_latest(self.registry)
