"""``/v1/descriptors``: the mobility descriptors of the active library (or of ``?version=``), and its
training windows in the latent space the descriptors cluster."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter

from server.deps import ActiveDep, ReaderDep, RegistryDep
from server.errors import ApiProblem
from server.routes import ERROR_RESPONSES, Limit, Offset
from server.routes.libraries import engine_for_version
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


@router.get(
    "/embeddings",
    responses=ERROR_RESPONSES,
    summary="The fleet's training windows in the latent space (first two PCA coordinates)",
)
def get_descriptor_embeddings(
    registry: RegistryDep,
    active: ActiveDep,
    _key: ReaderDep,
    version: str | None = None,
    mode: Literal["conditional", "unconditional"] = "conditional",
    limit: Limit = 100,
    offset: Offset = 0,
) -> api.DescriptorEmbeddings:
    """Each window's descriptor, vehicle and world, in the order the library stores them; ``mode``:
    the conditional embeddings z^c (the configuration given) or the unconditional z^u."""
    loaded = active.current()
    if version is None and loaded is None:
        raise ApiProblem(409, "no_active_library", "no library is active: give ?version=", field="version")
    wanted = registry.get_library(version).version if version is not None else None
    if loaded is not None and wanted in (None, loaded.version):
        library, descriptors = loaded.version, loaded.engine.models.descriptors
    else:
        assert wanted is not None
        library, descriptors = wanted, engine_for_version(active, wanted).models.descriptors
    a = descriptors.arrays
    rows = slice(offset, offset + limit)
    points = descriptors.plane(a["coords_c" if mode == "conditional" else "coords_u"][rows])
    vehicles, worlds = descriptors.vehicle_names, descriptors.world_names
    return api.DescriptorEmbeddings(
        library_version=library,
        mode=mode,
        total=len(a["labels"]),
        offset=offset,
        items=[
            api.DescriptorPoint(
                x=float(x),
                y=float(y),
                descriptor=int(label),
                vehicle=vehicles[v] if v < len(vehicles) else str(v),
                world=worlds[w] if w < len(worlds) else str(w),
            )
            for (x, y), label, v, w in zip(
                points, a["labels"][rows], a["vehicle"][rows], a["world"][rows], strict=True
            )
        ],
    )
