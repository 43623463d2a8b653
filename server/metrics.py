"""Prometheus metrics: job counts and durations come from the store (so they include every
worker process and survive restarts); upload bytes and requests are counted in the server, and
so are the live acquisitions' event streams (open, and waiting for a change)."""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, generate_latest
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily

from .store import Store

BUCKETS = (0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 300, 900, 3600, float("inf"))


class StoreCollector:
    def __init__(self, store: Store) -> None:
        self.store = store

    def collect(self):
        counts = self.store.job_counts()
        g = GaugeMetricFamily("cpi_cl_jobs", "Jobs by status", labels=["status"])
        for status, n in counts.items():
            g.add_metric([status], n)
        yield g
        yield GaugeMetricFamily("cpi_cl_queue_depth", "Jobs accepted and not yet running",
                                value=counts["accepted"])
        workers = self.store.workers()
        yield GaugeMetricFamily("cpi_cl_workers", "Registered worker processes",
                                value=len(workers))
        durations = self.store.durations()
        buckets, acc = [], 0
        for b in BUCKETS:
            acc = sum(1 for d in durations if d <= b)
            buckets.append((str(b) if b != float("inf") else "+Inf", acc))
        yield HistogramMetricFamily("cpi_cl_job_duration_seconds",
                                    "Start-to-finish time of successful jobs",
                                    buckets=buckets, sum_value=sum(durations))


class Metrics:
    """The server's registry. ``waiters`` counts the event streams waiting for a change of
    their acquisition now (0 when not given)."""

    def __init__(self, store: Store, waiters: Callable[[], int] | None = None) -> None:
        self.registry = CollectorRegistry()
        self.registry.register(StoreCollector(store))
        self.upload_bytes = Counter("cpi_cl_upload_bytes", "Bytes received by tus PATCH",
                                    registry=self.registry)
        self.requests = Counter("cpi_cl_http_requests", "HTTP requests answered",
                                ["method", "status"], registry=self.registry)
        self.event_streams = Gauge("cpi_cl_live_event_streams",
                                   "Server-Sent Event streams of live acquisitions open now",
                                   registry=self.registry)
        waiting = Gauge("cpi_cl_live_event_waiters",
                        "Event streams waiting for a change of their live acquisition now",
                        registry=self.registry)
        waiting.set_function(waiters or (lambda: 0))

    def render(self) -> bytes:
        return generate_latest(self.registry)
