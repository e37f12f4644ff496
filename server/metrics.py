"""Prometheus metrics of the server (``GET /metrics``), in a registry of the app's own so that several
apps in one process (the tests) never share counters. With ``--workers N``, ``vertiakd serve`` sets
:data:`MULTIPROC_ENV` to a folder of its own before the workers start: each worker writes its figures to
memory-mapped files there (prometheus_client's multiprocess mode) and ``/metrics`` answers the sum over
every worker, whichever worker serves the scrape."""

from __future__ import annotations

import os
import time

from prometheus_client import CollectorRegistry, Counter, Histogram, multiprocess, values
from starlette.types import ASGIApp, Message, Receive, Scope, Send

_LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
_BYTES_BUCKETS = tuple(float(1 << k) for k in range(10, 31, 2))  # 1 KiB .. 1 GiB


MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"


class Metrics:
    """The server's metrics; ``registry`` is what ``/metrics`` exposes: this process's figures, or with
    :data:`MULTIPROC_ENV` set, those of every process that shares its folder."""

    def __init__(self) -> None:
        own = CollectorRegistry(auto_describe=True)
        shared = os.environ.get(MULTIPROC_ENV)
        if shared:
            # prometheus_client picks file-backed values once, when it is imported: a process that imported
            # it before the variable was set would count in memory while /metrics read the files.
            if not getattr(values.ValueClass, "_multiprocess", False):
                raise RuntimeError(f"{MULTIPROC_ENV} was set after prometheus_client was imported")
            self.registry = CollectorRegistry()
            multiprocess.MultiProcessCollector(self.registry, path=shared)
        else:
            self.registry = own
        self.requests = Counter(
            "vertiakd_http_requests",
            "HTTP requests answered, by route template and status",
            ["method", "route", "status"],
            registry=own,
        )
        self.latency = Histogram(
            "vertiakd_http_request_duration_seconds",
            "Time from the request's arrival to the end of its response",
            ["method", "route"],
            buckets=_LATENCY_BUCKETS,
            registry=own,
        )
        self.upload_bytes = Histogram(
            "vertiakd_http_request_body_bytes",
            "Request body bytes received, by route template",
            ["route"],
            buckets=_BYTES_BUCKETS,
            registry=own,
        )
        self.prior_seconds = Histogram(
            "vertiakd_prior_compute_seconds",
            "Time the prior engine took for one log",
            buckets=_LATENCY_BUCKETS,
            registry=own,
        )
        self.prior_phase_seconds = Histogram(
            "vertiakd_prior_phase_seconds",
            "POST /v1/priors outside the engine: upload (arrival to the handler: body, multipart, auth), "
            "read (the form, the vehicle and the log, parsed and checked), queue (waiting for a prior "
            "slot), record (the registry)",
            ["phase"],
            buckets=_LATENCY_BUCKETS,
            registry=own,
        )


ARRIVAL = "vertiakd_arrival"  # key in the ASGI scope's state: perf_counter() when the request arrived


class MetricsMiddleware:
    """Counts and times every HTTP request under its route template (``/v1/vehicles/{vehicle_id}``, not
    the raw path, so ids never become labels); requests that match no route count as ``unmatched``."""

    def __init__(self, app: ASGIApp, *, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        scope.setdefault("state", {})[ARRIVAL] = start
        status = 500  # what the client sees if the app fails before answering
        received = 0

        async def counting_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
            return message

        async def recording_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, counting_receive, recording_send)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", "unmatched")
            method = scope["method"]
            self.metrics.requests.labels(method, template, str(status)).inc()
            self.metrics.latency.labels(method, template).observe(time.perf_counter() - start)
            if received:
                self.metrics.upload_bytes.labels(template).observe(received)
