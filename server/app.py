"""``create_app(settings) -> FastAPI``: the fleet server. ``uvicorn --factory server.app:create_app``
(what ``vertiakd serve`` runs) builds it from the environment.

The lifespan opens the registry (upgrading its schema), removes what killed processes left behind and
loads the active library's prior engine once; routes under ``/v1`` (OpenAPI at ``/docs``), probes and
metrics at the root.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

import torch
from fastapi import FastAPI
from starlette.concurrency import run_in_threadpool
from starlette.formparsers import MultiPartParser

from fleet_registry import Registry, open_registry
from fleet_registry.scratch import remove_abandoned
from server.active import LOAD_PREFIX, ActiveLibrary
from server.errors import install_error_handlers
from server.limits import BodyLimit, RequestLimits
from server.metrics import Metrics, MetricsMiddleware
from server.routes import console, descriptors, health, libraries, priors, vehicles
from server.routes.libraries import PUBLISH_PREFIX
from server.settings import Settings
from server.slots import PriorSlots
from vertiakd import __version__
from vertiakd.api import API_PREFIX
from vertiakd.heap import retain_heap

log = logging.getLogger("server")


def _remove_what_killed_processes_left(registry: Registry) -> None:
    """Remove what killed processes left: partial blobs in the artifact store, upload and library-load
    folders in the temp dir. Their locks tell (fleet_registry.scratch): other live workers keep theirs."""
    temp = Path(tempfile.gettempdir())
    folders = [path for prefix in (PUBLISH_PREFIX, LOAD_PREFIX) for path in temp.glob(f"{prefix}*")]
    for path, size in [*registry.store.remove_abandoned(), *remove_abandoned(folders)]:
        log.warning("removed %s (%d bytes), left by a process that was killed", path, size)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        torch.set_num_threads(settings.torch_threads)
        log.info(
            "priors on %d slot(s) of %d torch thread(s), GOMP_SPINCOUNT=%s",
            settings.prior_slots,
            settings.torch_threads,
            os.environ.get("GOMP_SPINCOUNT", "libgomp's default"),
        )
        if settings.retain_heap and not retain_heap():
            log.info("retain_heap: malloc is not glibc's, left as it is")
        registry = await run_in_threadpool(open_registry, settings.registry_url, settings.artifact_dir)
        await run_in_threadpool(_remove_what_killed_processes_left, registry)
        active = ActiveLibrary(registry, settings.active_check_s, settings.torch_device)
        await run_in_threadpool(active.refresh)
        app.state.registry = registry
        app.state.active = active
        # Priors compute on these threads only: torch's OpenMP keeps a team of workers per calling
        # thread, and the teams of several threads fight over the cores (bundles/README.md).
        # Shortest log first (server.slots): a one-minute prior never waits behind queued longer logs.
        app.state.prior_pool = PriorSlots(settings.prior_slots)
        try:
            yield
        finally:
            app.state.prior_pool.shutdown(wait=True, cancel_futures=True)
            registry.close()

    app = FastAPI(
        title="VertiAKD fleet server",
        summary="alpha_prior for a new vehicle's one-minute log, from the fleet library in the registry",
        version=__version__,
        lifespan=lifespan,
    )
    # Process-wide: Starlette reads its spool size from the parser class.
    MultiPartParser.spool_max_size = settings.upload_spool_bytes
    app.state.settings = settings
    app.state.metrics = Metrics()
    install_error_handlers(app)
    # Each router carries its full prefix, so a route's template (a metrics label) is its whole path.
    for resource in (health, priors, vehicles, libraries, descriptors):
        app.include_router(resource.router)
    console.install(app)
    # The last added is the outermost: metrics count the limits' 413s and timeouts too.
    app.add_middleware(
        RequestLimits,
        default=BodyLimit(settings.max_json_bytes, "body", "VERTIAKD_MAX_JSON_BYTES"),
        routes={
            ("POST", f"{API_PREFIX}/priors"): BodyLimit(
                settings.max_upload_bytes, "log", "VERTIAKD_MAX_UPLOAD_BYTES"
            ),
            ("POST", f"{API_PREFIX}/libraries"): BodyLimit(
                settings.max_bundle_bytes, "bundle", "VERTIAKD_MAX_BUNDLE_BYTES"
            ),
        },
        timeout_s=settings.request_timeout_s,
    )
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    return app
