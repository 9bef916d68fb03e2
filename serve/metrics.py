"""The service's Prometheus metrics (prometheus-client), in one registry per app, served at ``GET /metrics``."""

from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

#: Stages of a forecast request, each a label of ``vrd_stage_seconds`` observed once per forecast answered (the
#: route's waits summed): receiving the body, waiting for the featurizing thread, featurizing, waiting for the
#: batch worker, the batch's encode and dream, and the whole.
STAGES = ("read", "featurize_wait", "featurize", "queue", "encode", "dream", "total")
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64)


class Metrics:
    """Requests by route and status, stage latencies, in-flight requests, queue depth, rejections, batch sizes and
    open sessions and their bytes (maps, and windows at their most), and the bytes of the bodies in flight.
    ``queue_depth``, ``sessions_open``, ``session_bytes`` and ``body_bytes`` read their value at scrape time
    (``set_function``)."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self):
        self.registry = registry = CollectorRegistry()
        self.requests = Counter(
            "vrd_requests", "HTTP requests by route template and status", ["route", "status"], registry=registry
        )
        self.stage_seconds = Histogram(
            "vrd_stage_seconds", "forecast latency per stage", ["stage"], buckets=_LATENCY_BUCKETS, registry=registry
        )
        self.in_flight = Gauge("vrd_requests_in_flight", "HTTP requests being handled", registry=registry)
        self.queue_depth = Gauge("vrd_queue_depth", "admitted forecasts the batch worker has not taken yet", registry=registry)
        self.rejections = Counter("vrd_rejections", "requests answered 503, by reason", ["reason"], registry=registry)
        self.batch_size = Histogram(
            "vrd_batch_size", "requests per batch the worker ran", buckets=_BATCH_BUCKETS, registry=registry
        )
        self.sessions_open = Gauge("vrd_sessions_open", "streaming sessions open", registry=registry)
        self.body_bytes = Gauge("vrd_body_bytes_in_flight", "bytes the bodies of the requests in flight hold "
                                "(by Content-Length once read, or a chunked body's bytes so far)", registry=registry)
        self.session_bytes = Gauge("vrd_session_bytes", "bytes the open sessions' maps hold, and their windows at their most", registry=registry)

    def observe_batch(self, size: int, stages: dict) -> None:
        self.batch_size.observe(size)
        for seconds in stages.pop("queue", []):
            self.stage_seconds.labels("queue").observe(seconds)
        for stage, seconds in stages.items():  # the batch's encode and dream time is each member's
            for _ in range(size):
                self.stage_seconds.labels(stage).observe(seconds)

    def observe_stage(self, stage: str, seconds: float) -> None:
        self.stage_seconds.labels(stage).observe(seconds)

    def reject(self, reason) -> None:
        self.rejections.labels(getattr(reason, "value", str(reason))).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)
