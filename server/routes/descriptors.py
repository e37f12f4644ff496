"""``/v1/descriptors``: the mobility descriptors of the active library (or of ``?version=``)."""

from __future__ import annotations

from fastapi import APIRouter

from server.deps import ReaderDep, RegistryDep
from server.errors import ApiProblem
from server.routes import ERROR_RESPONSES
from vertiakd import api
from vertiakd.api import API_PREFIX

router = APIRouter(prefix=f"{API_PREFIX}/descriptors", tags=["descriptors"])


@router.get("", responses=ERROR_RESPONSES, summary="Descriptor clusters: sizes, centroids, members")
def get_descriptors(registry: RegistryDep, _key: ReaderDep, version: str | None = None) -> api.Descriptors:
    library = registry.get_library(version) if version is not None else registry.active_library()
    if library is None:
        raise ApiProblem(409, "no_active_library", "no library is active: give ?version=", field="version")
    if library.descriptors is None:
        raise ApiProblem(
            404, "not_found", f"library {library.version} has no descriptor document", field="descriptors"
        )
    return api.Descriptors(library_version=library.version, descriptors=library.descriptors)
