"""``/v1/priors``: compute ``alpha_prior`` for a new vehicle's log, and the record of past requests."""

from __future__ import annotations

import json
import time
from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, Request, Response, UploadFile, status
from pydantic import ValidationError

from fleet_registry import NewPrior
from fleet_registry.records import MAX_LATENT_POINTS
from server.convert import prior_out
from server.deps import (
    EngineDep,
    FilledFormDep,
    MetricsDep,
    PriorPoolDep,
    RegistryDep,
    SettingsDep,
    VehicleKeyDep,
    ViewerDep,
)
from server.errors import ApiProblem
from server.limits import Outcome
from server.metrics import ARRIVAL
from server.routes import BODY_ERROR_RESPONSES, ERROR_RESPONSES, Limit, Offset
from vertiakd import api
from vertiakd.api import API_PREFIX, ErrorResponse
from vertiakd.config import VehicleConfig
from vertiakd.logs import declared_transitions, max_log_bytes, read_log
from vertiakd.prior import PriorResult

router = APIRouter(prefix=f"{API_PREFIX}/priors", tags=["priors"])


def _timed_out() -> ApiProblem:
    """What a request the timeout has answered ends with (its response is dropped; logs see it)."""
    return ApiProblem(503, "timeout", "the request timeout answered before the prior was recorded")


def parse_config(text: str) -> VehicleConfig:
    """``"mass_scale,tire_friction,spring_scale"``, a JSON 3-list or a JSON object of the three."""
    text = text.strip()
    try:
        if text.startswith("{"):
            return VehicleConfig.model_validate_json(text)
        if text.startswith("["):
            return VehicleConfig.from_array(json.loads(text))
        return VehicleConfig.parse(text)
    # ValidationError and JSONDecodeError are ValueErrors; json.loads recurses into nested lists.
    except (ValueError, TypeError, RecursionError) as exc:
        reason = str(exc)
        if isinstance(exc, ValidationError):
            first = exc.errors()[0]
            reason = ": ".join(filter(None, (".".join(map(str, first["loc"])), first["msg"])))
        raise ApiProblem(
            422,
            "invalid_config",
            f"{reason}; give mass_scale,tire_friction,spring_scale as 'a,b,c' or JSON",
            field="config",
        ) from exc


def _platform(logged: str | None, registered: str | None, vehicle_id: str | None) -> str | None:
    """The prior's platform: the log's, else the registered vehicle's; 422 when the two differ (a log of
    another vehicle, or a vehicle registered as another platform)."""
    if logged is not None and registered is not None and logged != registered:
        raise ApiProblem(
            422,
            "platform_mismatch",
            f"the log names platform {logged!r}; vehicle {vehicle_id!r} is registered as {registered!r}",
            field="log",
        )
    return logged or registered


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses={
        **BODY_ERROR_RESPONSES,
        503: {
            "model": ErrorResponse,
            "description": "the active library failed to load, or the request timed out before the "
            "prior was recorded (nothing is recorded then)",
        },
    },
    summary="Compute alpha_prior for a new vehicle's one-minute log",
)
# A plain ``def``: FastAPI runs it in its threadpool, so parsing, the engine's CPU work and the
# registry write never block the event loop, and concurrent requests use every core.
def request_prior(
    request: Request,
    response: Response,
    key: VehicleKeyDep,  # first: a request without the right key learns nothing else
    _filled: FilledFormDep,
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
    vehicle_id: Annotated[
        str | None,
        Form(description="a registered vehicle the prior is for: one bound to the key, unless it is admin"),
    ] = None,
) -> api.PriorResponse:
    """The configuration is ``config`` when given, else the registered vehicle's (``vehicle_id``); with
    neither, the prior is unconditional (``conditional`` false). A field sent empty (``config=``) is
    refused with 422, not read as left out.

    Needs the vehicle or admin scope. A vehicle key may name only a vehicle bound to it (403 naming
    ``vehicle_id`` otherwise, before anything is computed or recorded) or none; admin, any vehicle."""
    # Seconds per phase, for the Server-Timing header and the metrics.
    handled = time.perf_counter()
    phases = {"upload": handled - getattr(request.state, ARRIVAL, handled)}
    configuration = parse_config(config) if config is not None else None
    source: Literal["request", "vehicle"] | None = "request" if configuration is not None else None
    registered_platform: str | None = None
    if vehicle_id is not None:
        # 404 for an unknown id (the client then registers it, which binds it) before 403 for one not
        # bound: registration's 409 tells any vehicle key which ids exist anyway.
        vehicle = registry.get_vehicle(vehicle_id)
        if not key.has_scope("admin") and not registry.is_bound(key.id, vehicle_id):
            raise ApiProblem(
                403,
                "forbidden",
                f"key {key.id} ({key.name}) is not bound to vehicle {vehicle_id!r}: an admin binds it "
                f"with `vertiakd keys bind {key.id} {vehicle_id}`",
                field="vehicle_id",
            )
        if configuration is None and vehicle.configuration is not None:
            configuration, source = vehicle.configuration, "vehicle"
        registered_platform = vehicle.platform

    # "warn": the engine serves it and says so in its warnings.
    if (
        settings.out_of_range_config == "reject"
        and configuration
        and (problems := configuration.out_of_range())
    ):
        raise ApiProblem(
            422, "config_out_of_range", f"outside the training ranges: {'; '.join(problems)}", field="config"
        )

    low = settings.min_transitions or loaded.engine.window
    # No log of the accepted length in the stored dtypes decompresses to more (README, "Fleet server").
    max_bytes = max_log_bytes(settings.max_transitions, loaded.engine.models.preset.patch.size)

    # The headers (and the metadata, at most 1 MiB) are read here, nothing else decompressed: the log is
    # refused by its length before it waits, and queued by it (server.slots: shortest first).
    headers = time.perf_counter()
    transitions = declared_transitions(log.file)
    if not low <= transitions <= settings.max_transitions:
        raise ApiProblem(
            422,
            "transitions_out_of_range",
            f"the log has {transitions} transitions; the server takes {low} to "
            f"{settings.max_transitions} (at least one embedding window of L={loaded.engine.window})",
            field="log",
        )
    queued = time.perf_counter()
    # Reading shares the prior slots with the engine, so at most prior_slots logs are decompressed at
    # once and a request waiting for a slot holds only its upload (in memory up to
    # VERTIAKD_UPLOAD_SPOOL_BYTES, read in place: no copy).
    outcome: Outcome = request.state.outcome

    def compute() -> tuple[PriorResult, str | None]:
        if outcome.abandoned:  # queued past the timeout: its client already has its 503
            raise _timed_out()
        start = time.perf_counter()
        phases["queue"] = start - queued
        parsed = read_log(log.file, max_uncompressed_bytes=max_bytes)
        read = time.perf_counter()
        phases["read"] = read - start + queued - headers  # the headers, then the arrays
        platform = _platform(parsed.meta.platform, registered_platform, vehicle_id)
        out = loaded.engine.prior(parsed, configuration)
        phases["engine"] = time.perf_counter() - read
        return out, platform

    result, platform = pool.submit(compute, size=transitions).result()
    latency_s = phases["engine"]
    computed = time.perf_counter()
    metrics.prior_seconds.observe(latency_s)

    if not outcome.commit():  # the timeout answered meanwhile: a prior its client never got is not kept
        raise _timed_out()
    ranked, descriptors = result.descriptors, loaded.engine.models.descriptors
    coords = result.coords
    latent = None if coords is None else descriptors.plane(coords, MAX_LATENT_POINTS).tolist()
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
            ood_score=result.ood_score,
            ood_threshold=result.ood_threshold,
            phases_ms={k: round(v * 1e3, 3) for k, v in phases.items()},
            platform=platform,
        ),
        latent=latent,
    )
    phases["record"] = time.perf_counter() - computed
    for phase in ("upload", "read", "queue", "record"):
        metrics.prior_phase_seconds.labels(phase).observe(phases[phase])
    response.headers["Server-Timing"] = ", ".join(f"{k};dur={v * 1e3:.2f}" for k, v in phases.items())
    return api.PriorResponse(
        **dict(prior_out(record)),
        transitions=transitions,
        windows=result.windows,
        config_source=source if result.conditional else None,
    )


@router.get("", responses=ERROR_RESPONSES, summary="Past prior requests, newest first")
def list_priors(
    registry: RegistryDep,
    viewer: ViewerDep,
    vehicle_id: str | None = None,
    limit: Limit = 100,
    offset: Offset = 0,
) -> list[api.Prior]:
    """Every prior for an operator or admin key; for a vehicle key, those it requested and those for
    vehicles bound to it (a ``vehicle_id`` not bound to it is 404, as an unknown one). Always needs a
    key."""
    priors = registry.list_priors(vehicle_id=vehicle_id, limit=limit, offset=offset, visible_to=viewer)
    return [prior_out(r) for r in priors]


@router.get("/{request_id}", responses=ERROR_RESPONSES, summary="One past prior request")
def get_prior(registry: RegistryDep, viewer: ViewerDep, request_id: str) -> api.Prior:
    """Any prior for an operator or admin key; for a vehicle key, one it requested or for a vehicle
    bound to it (404 otherwise, as for an unknown id). Always needs a key."""
    return prior_out(registry.get_prior(request_id, visible_to=viewer))


@router.get(
    "/{request_id}/embeddings",
    responses=ERROR_RESPONSES,
    summary="A past prior's log windows in its library's latent space",
)
def get_prior_embeddings(
    registry: RegistryDep, viewer: ViewerDep, request_id: str, limit: Limit = 100, offset: Offset = 0
) -> api.PriorEmbeddings:
    """Visible as the prior itself (``GET /v1/priors/{request_id}``); the points are in time order."""
    prior = registry.get_prior(request_id, visible_to=viewer)
    total, points = registry.prior_latent(request_id, visible_to=viewer, limit=limit, offset=offset)
    return api.PriorEmbeddings(
        request_id=prior.id,
        library_version=prior.library_version,
        total=total,
        offset=offset,
        items=[api.LatentPoint(x=x, y=y) for x, y in points],
    )
