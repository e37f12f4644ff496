"""Probes and metrics, outside ``/v1`` and without keys: ``/healthz`` (the process answers),
``/readyz`` (a library is loaded and the registry answers; 503 with the reason otherwise), ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from server.deps import ActiveDep, MetricsDep
from vertiakd import __version__, api

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="Liveness")
async def healthz() -> api.Health:
    return api.Health(version=__version__)


@router.get(
    "/readyz",
    responses={503: {"model": api.Ready, "description": "not ready, with the reason"}},
    summary="Readiness: a library is active and loaded",
)
def readyz(active: ActiveDep, response: Response) -> api.Ready:
    try:
        loaded = active.current()
    except Exception as exc:  # a probe answers whatever failed: that failure is the reason
        response.status_code = 503
        return api.Ready(status="not_ready", library_version=None, reason=f"registry unavailable: {exc}")
    if loaded is None:
        response.status_code = 503
        reason = active.error or "no library is active: publish one with --activate"
        return api.Ready(status="not_ready", library_version=None, reason=reason)
    return api.Ready(status="ready", library_version=loaded.version)


@router.get(
    "/metrics", response_class=Response, summary="Prometheus metrics of the server, summed over its workers"
)
async def metrics(metrics: MetricsDep) -> Response:
    return Response(generate_latest(metrics.registry), media_type=CONTENT_TYPE_LATEST)
