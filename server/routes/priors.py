"""``/v1/priors``: compute ``alpha_prior`` for a new vehicle's log, and the record of past requests."""

from __future__ import annotations

import json
import time
from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, Request, Response, UploadFile, status
from pydantic import ValidationError

from fleet_registry import NewPrior
from server.convert import prior_out
from server.deps import (
    EngineDep,
    MetricsDep,
    PriorPoolDep,
    ReaderDep,
    RegistryDep,
    SettingsDep,
    VehicleKeyDep,
)
from server.errors import ApiProblem
from server.metrics import ARRIVAL
from server.routes import ERROR_RESPONSES, Limit, Offset
from vertiakd import api
from vertiakd.api import API_PREFIX
from vertiakd.config import VehicleConfig
from vertiakd.logs import read_log
from vertiakd.prior import PriorResult

router = APIRouter(prefix=f"{API_PREFIX}/priors", tags=["priors"])

# Expanded bytes of an upload per compressed byte that a log may reach (patches of flat terrain
# compress well); beyond it the archive is refused before it is decompressed.
_MAX_EXPANSION = 32


def parse_config(text: str) -> VehicleConfig:
    """``"mass_scale,tire_friction,spring_scale"``, a JSON 3-list or a JSON object of the three."""
    text = text.strip()
    try:
        if text.startswith("{"):
            return VehicleConfig.model_validate_json(text)
        if text.startswith("["):
            return VehicleConfig.from_array(json.loads(text))
        return VehicleConfig.parse(text)
    except (ValueError, TypeError) as exc:  # ValidationError and JSONDecodeError are ValueErrors
        reason = exc.errors()[0]["msg"] if isinstance(exc, ValidationError) else str(exc)
        raise ApiProblem(
            422,
            "invalid_config",
            f"{reason}; give mass_scale,tire_friction,spring_scale as 'a,b,c' or JSON",
            field="config",
        ) from exc


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses=ERROR_RESPONSES,
    summary="Compute alpha_prior for a new vehicle's one-minute log",
)
# A plain ``def``: FastAPI runs it in its threadpool, so parsing, the engine's CPU work and the
# registry write never block the event loop, and concurrent requests use every core.
def request_prior(
    request: Request,
    response: Response,
    key: VehicleKeyDep,  # first: a request without the right key learns nothing else
    settings: SettingsDep,
    registry: RegistryDep,
    loaded: EngineDep,
    metrics: MetricsDep,
    pool: PriorPoolDep,
    log: Annotated[UploadFile, File(description="the log file (vertiakd log format, .npz)")],
    config: Annotated[
        str | None,
        Form(description="mass_scale,tire_friction,spring_scale ('a,b,c' or JSON); default: the vehicle's"),
    ] = None,
    vehicle_id: Annotated[str | None, Form(description="a registered vehicle the prior is for")] = None,
) -> api.PriorResponse:
    # Seconds per phase, for the Server-Timing header and the metrics.
    handled = time.perf_counter()
    phases = {"upload": handled - getattr(request.state, ARRIVAL, handled)}
    configuration = parse_config(config) if config is not None else None
    source: Literal["request", "vehicle"] | None = "request" if configuration is not None else None
    if vehicle_id is not None:
        vehicle = registry.get_vehicle(vehicle_id)
        if configuration is None and vehicle.configuration is not None:
            configuration, source = vehicle.configuration, "vehicle"

    # "warn": the engine serves it and says so in its warnings.
    if (
        settings.out_of_range_config == "reject"
        and configuration
        and (problems := configuration.out_of_range())
    ):
        raise ApiProblem(
            422, "config_out_of_range", f"outside the training ranges: {'; '.join(problems)}", field="config"
        )

    # The parsed upload is read in place (in memory up to VERTIAKD_UPLOAD_SPOOL_BYTES): no 3 MB copy.
    parsed = read_log(log.file, max_uncompressed_bytes=_MAX_EXPANSION * settings.max_upload_bytes)
    low = settings.min_transitions or loaded.engine.window
    if not low <= len(parsed) <= settings.max_transitions:
        raise ApiProblem(
            422,
            "transitions_out_of_range",
            f"the log has {len(parsed)} transitions; the server takes {low} to {settings.max_transitions} "
            f"(at least one embedding window of L={loaded.engine.window})",
            field="log",
        )

    read = time.perf_counter()
    phases["read"] = read - handled

    def compute() -> tuple[PriorResult, float, float]:
        start = time.perf_counter()
        out = loaded.engine.prior(parsed, configuration)
        return out, start, time.perf_counter() - start

    result, started, latency_s = pool.submit(compute).result()
    phases["queue"], phases["engine"] = started - read, latency_s
    computed = time.perf_counter()
    metrics.prior_seconds.observe(latency_s)

    ranked = result.descriptors
    record = registry.record_prior(
        NewPrior(
            library_version=loaded.version,
            conditional=result.conditional,
            descriptor_ids=tuple(d.descriptor for d in ranked),
            swd=tuple(d.swd for d in ranked),
            weights=tuple(d.weight for d in ranked),
            retained=tuple(d.descriptor for d in ranked if d.retained),
            alpha_prior=tuple(result.alpha_prior.tolist()),
            latency_ms=latency_s * 1e3,
            vehicle_id=vehicle_id,
            configuration=configuration if result.conditional else None,
            warnings=tuple(result.warnings),
            ood=result.out_of_distribution,
            api_key_id=key.id,
            requested_by=key.name,
        )
    )
    phases["record"] = time.perf_counter() - computed
    for phase in ("upload", "read", "queue", "record"):
        metrics.prior_phase_seconds.labels(phase).observe(phases[phase])
    response.headers["Server-Timing"] = ", ".join(f"{k};dur={v * 1e3:.2f}" for k, v in phases.items())
    return api.PriorResponse(
        **dict(prior_out(record)),
        transitions=len(parsed),
        windows=result.windows,
        ood_score=result.ood_score,
        ood_threshold=result.ood_threshold,
        config_source=source if result.conditional else None,
    )


@router.get("", responses=ERROR_RESPONSES, summary="Past prior requests, newest first")
def list_priors(
    registry: RegistryDep,
    _key: ReaderDep,
    vehicle_id: str | None = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> list[api.Prior]:
    return [prior_out(r) for r in registry.list_priors(vehicle_id=vehicle_id, limit=limit, offset=offset)]


@router.get("/{request_id}", responses=ERROR_RESPONSES, summary="One past prior request")
def get_prior(registry: RegistryDep, _key: ReaderDep, request_id: str) -> api.Prior:
    return prior_out(registry.get_prior(request_id))
