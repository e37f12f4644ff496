"""Dependency aliases for the routes: the settings, the registry, the active library and API keys.

Keys come in the ``X-API-Key`` header; the registry stores only their hashes and compares in constant
time. Scopes:

- ``vehicle``: registers vehicles (each one it registers is bound to it) and requests priors, for the
  vehicles bound to it only (``vertiakd keys create --vehicle``, ``vertiakd keys bind``) or for none;
  it reads those vehicles and the priors it made or that are for them.
- ``operator``: reads every vehicle and every prior; writes nothing.
- ``admin``: publishes and switches libraries, and may do all the others may, for any vehicle.

Libraries, descriptors and bundles are for any valid key, and for none with
``VERTIAKD_ALLOW_UNAUTHENTICATED_READS``; vehicles and prior history always need a key. 401 without a
key or with a bad or revoked one, 403 with a valid key that lacks the scope or acts for a vehicle not
bound to it; a vehicle or prior the key may not read is 404, as if it did not exist.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader
from starlette.concurrency import run_in_threadpool

from fleet_registry import ApiKeyRecord, Registry
from server.active import ActiveLibrary, Loaded
from server.errors import ApiProblem
from server.metrics import Metrics
from server.settings import Settings
from server.slots import PriorSlots
from vertiakd.api import API_KEY_HEADER

_key_header = APIKeyHeader(
    name=API_KEY_HEADER, auto_error=False, description="a key from `vertiakd keys create`"
)


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_registry(request: Request) -> Registry:
    return request.app.state.registry


async def get_active(request: Request) -> ActiveLibrary:
    return request.app.state.active


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def get_prior_pool(request: Request) -> PriorSlots:
    return request.app.state.prior_pool


# Plain attribute reads: async, so they cost no thread hop.
SettingsDep = Annotated[Settings, Depends(get_settings)]
RegistryDep = Annotated[Registry, Depends(get_registry)]
ActiveDep = Annotated[ActiveLibrary, Depends(get_active)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
# The threads priors compute on (Settings.prior_slots of them; see create_app).
PriorPoolDep = Annotated[PriorSlots, Depends(get_prior_pool)]


async def refuse_empty_fields(request: Request) -> None:
    """422 for a form field sent empty: FastAPI reads one as left out, and ``config=`` would silently
    give an unconditional prior. The form is the one FastAPI already parsed (Starlette caches it)."""
    for name, value in (await request.form()).multi_items():
        if value == "":
            raise ApiProblem(
                422, "invalid_request", f"{name}: is empty; leave the field out instead", field=name
            )


# After the key's dependency in a route's parameters: a request without the right key learns nothing.
FilledFormDep = Annotated[None, Depends(refuse_empty_fields)]


async def get_engine(active: ActiveDep) -> Loaded:
    """The active library's engine; 409 when no library is active, 503 when it failed to load.

    Async, with the registry read of a due check on a worker thread: most requests find the check
    fresh, and a sync dependency would cost each of them a thread hop.
    """
    loaded = await run_in_threadpool(active.current) if active.stale else active.loaded
    if loaded is not None:
        return loaded
    if active.error is not None:
        raise ApiProblem(503, "library_unavailable", active.error, field="library")
    raise ApiProblem(
        409, "no_active_library", "no library is active: publish one with activation", field="library"
    )


EngineDep = Annotated[Loaded, Depends(get_engine)]


TokenDep = Annotated[str | None, Security(_key_header)]


def authenticate(registry: RegistryDep, token: TokenDep) -> ApiKeyRecord:
    if not token:
        raise ApiProblem(
            401,
            "unauthorized",
            f"missing {API_KEY_HEADER} header",
            field=API_KEY_HEADER,
            headers={"WWW-Authenticate": API_KEY_HEADER},
        )
    key = registry.authenticate(token)
    if key is None:
        raise ApiProblem(
            401,
            "unauthorized",
            "unknown, malformed or revoked API key",
            field=API_KEY_HEADER,
            headers={"WWW-Authenticate": API_KEY_HEADER},
        )
    return key


def require_scope(*scopes: str) -> Callable[[Registry, str | None], ApiKeyRecord]:
    """A dependency admitting keys that hold any of ``scopes``."""

    # Authenticates itself rather than depending on authenticate: each sync dependency is a hop to a
    # worker thread, and a prior request already takes two more.
    def check(registry: RegistryDep, token: TokenDep) -> ApiKeyRecord:
        key = authenticate(registry, token)
        if not any(key.has_scope(s) for s in scopes):
            raise ApiProblem(
                403,
                "forbidden",
                f"key {key.id} ({key.name}) has scopes {list(key.scopes)}; this needs {' or '.join(scopes)}",
                field=API_KEY_HEADER,
            )
        return key

    return check


AdminKeyDep = Annotated[ApiKeyRecord, Depends(require_scope("admin"))]
VehicleKeyDep = Annotated[ApiKeyRecord, Depends(require_scope("vehicle"))]  # admin keys too


def viewer(registry: RegistryDep, token: TokenDep) -> str | None:
    """Whose vehicles and prior history a request may read: None for all (an operator or admin key),
    else the vehicle key's id. Always needs a key: ``allow_unauthenticated_reads`` does not cover them."""
    key = authenticate(registry, token)
    return None if key.has_scope("operator") else key.id


ViewerDep = Annotated[str | None, Depends(viewer)]


def reader(settings: SettingsDep, registry: RegistryDep, token: TokenDep) -> ApiKeyRecord | None:
    """Any valid key, or none with ``VERTIAKD_ALLOW_UNAUTHENTICATED_READS`` (a key sent is checked)."""
    if not token and settings.allow_unauthenticated_reads:
        return None
    return authenticate(registry, token)


ReaderDep = Annotated[ApiKeyRecord | None, Depends(reader)]
