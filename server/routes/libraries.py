"""``/v1/libraries``: publish bundles, list and read library versions, switch the active one, and
download a version's bundle (what a vehicle client runs).

A publish uploads the bundle as a tar (``vertiakd.bundle_tar``: ``vertiakd publish`` makes it, or
``tar -C BUNDLE_DIR -cf - .``) in the multipart file field ``bundle``. The server verifies every hash,
builds a prior engine from it (a library that cannot serve priors is refused with 422) and only then
stores it, in one registry transaction together with the activation when ``activate`` is true.
"""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, File, Form, Response, UploadFile, status

from fleet_registry.scratch import locked_temp_dir
from server.active import ActiveLibrary
from server.convert import activation_out, library_out
from server.deps import ActiveDep, AdminKeyDep, FilledFormDep, ReaderDep, RegistryDep, SettingsDep
from server.errors import ApiProblem
from server.routes import BODY_ERROR_RESPONSES, ERROR_RESPONSES, Limit, Offset
from vertiakd import api, bundle_tar
from vertiakd.api import API_PREFIX
from vertiakd.bundle import Bundle, BundleError
from vertiakd.prior import PriorEngine

router = APIRouter(prefix=f"{API_PREFIX}/libraries", tags=["libraries"])
log = logging.getLogger("server")

TAR_MEDIA_TYPE = "application/x-tar"
PUBLISH_PREFIX = "vertiakd-publish-"  # temp folders of uploads (a killed process's: removed on start)


def _engine_for(active: ActiveLibrary, bundle: Bundle) -> PriorEngine:
    try:
        return active.engine(bundle)
    except Exception as exc:  # whatever the bundle's content makes the engine raise, it is the bundle's fault
        log.warning("library %s cannot serve priors", bundle.version, exc_info=exc)
        raise ApiProblem(
            422, "invalid_bundle", f"library {bundle.version} cannot serve priors: {exc}", field="bundle"
        ) from exc


def engine_for_version(active: ActiveLibrary, version: str) -> PriorEngine:
    try:
        return active.load(version)
    except Exception as exc:  # as above: a stored library the engine refuses is that library's fault
        log.warning("library %s cannot serve priors", version, exc_info=exc)
        raise ApiProblem(
            422, "invalid_library", f"library {version} cannot serve priors: {exc}", field="version"
        ) from exc


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses={200: {"model": api.Published, "description": "already published"}, **BODY_ERROR_RESPONSES},
    summary="Publish a bundle (201; 200 when that version already exists)",
)
def publish_library(
    key: AdminKeyDep,
    _filled: FilledFormDep,
    settings: SettingsDep,
    registry: RegistryDep,
    active: ActiveDep,
    response: Response,
    bundle: Annotated[UploadFile, File(description="the bundle directory as a tar (gzip allowed)")],
    activate: Annotated[bool, Form(description="make it the active library")] = False,
) -> api.Published:
    with locked_temp_dir(PUBLISH_PREFIX) as tmp:
        try:
            opened = bundle_tar.unpack(
                bundle.file, tmp / "bundle", max_unpacked_bytes=settings.max_bundle_bytes
            )
        except BundleError as exc:
            raise ApiProblem(422, "invalid_bundle", str(exc), field="bundle") from exc
        engine = _engine_for(active, opened)
        published = registry.publish_library(opened.directory, activate=activate, actor=key.name)
    if activate:
        active.install(published.library.version, engine)
    if not published.created:
        response.status_code = status.HTTP_200_OK
    return api.Published(
        library=library_out(published.library), created=published.created, activated=activate
    )


@router.get("", responses=ERROR_RESPONSES, summary="Library versions, newest first")
def list_libraries(
    registry: RegistryDep, _key: ReaderDep, limit: Limit = 100, offset: Offset = 0
) -> list[api.Library]:
    return [library_out(r) for r in registry.list_libraries(limit=limit, offset=offset)]


@router.get("/active", responses=ERROR_RESPONSES, summary="The active library")
def get_active(registry: RegistryDep, _key: ReaderDep) -> api.Library:
    library = registry.active_library()
    if library is None:
        raise ApiProblem(409, "no_active_library", "no library is active", field="library")
    return library_out(library)


@router.put("/active", responses=BODY_ERROR_RESPONSES, summary="Switch the active library")
def set_active(
    key: AdminKeyDep, registry: RegistryDep, active: ActiveDep, body: api.ActivateRequest
) -> api.Activation:
    """What a client sees during a switch: the worker that answered serves the new library from this
    response on; other workers (and processes) over the same registry serve the previous one for up to
    ``VERTIAKD_ACTIVE_CHECK_S`` seconds. Every prior response names the ``library_version`` it used.
    Of concurrent switches, the one the registry committed last is what every worker ends up serving."""
    version = registry.get_library(body.version).version
    loaded = active.current()
    # Load before switching: a library the engine refuses never becomes active.
    engine = loaded.engine if loaded and loaded.version == version else engine_for_version(active, version)
    record = registry.set_active(version, actor=key.name)
    active.install(version, engine)
    return activation_out(record)


@router.post("/active/rollback", responses=ERROR_RESPONSES, summary="Return to the previously active library")
def rollback_active(key: AdminKeyDep, registry: RegistryDep, active: ActiveDep) -> api.Activation:
    record = registry.rollback_active(actor=key.name)
    active.refresh()
    return activation_out(record)


@router.get("/activations", responses=ERROR_RESPONSES, summary="Switches of the active library, newest first")
def list_activations(
    registry: RegistryDep, _key: ReaderDep, limit: Limit = 100, offset: Offset = 0
) -> api.ActivationPage:
    """Every activation and rollback, with who made it and when (before ``/{version}``: not a version)."""
    return api.ActivationPage(
        total=registry.count_activations(),
        offset=offset,
        items=[activation_out(r) for r in registry.activation_history(limit=limit, offset=offset)],
    )


@router.get("/{version}", responses=ERROR_RESPONSES, summary="One library version (or a unique prefix)")
def get_library(registry: RegistryDep, _key: ReaderDep, version: str) -> api.Library:
    return library_out(registry.get_library(version))


@router.get(
    "/{version}/bundle",
    response_class=Response,
    responses={
        200: {"content": {TAR_MEDIA_TYPE: {}}, "description": "the bundle as a tar"},
        **ERROR_RESPONSES,
    },
    summary="Download a library's bundle (verified files, as a tar)",
)
def download_bundle(registry: RegistryDep, _key: ReaderDep, version: str) -> Response:
    files = registry.bundle_files(version)
    full = files.manifest.version
    return Response(
        bundle_tar.pack(files.manifest, files.files),
        media_type=TAR_MEDIA_TYPE,
        headers={
            "Content-Disposition": f'attachment; filename="vertiakd-bundle-{full[:12]}.tar"',
            "ETag": f'"{full}"',
            "Cache-Control": "public, max-age=31536000, immutable",  # a version never changes
        },
    )
