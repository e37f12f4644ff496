"""``/v1/vehicles``: register vehicles, list them, one with its prior history. Who sees which vehicles:
``server.deps``."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.convert import prior_out, vehicle_out
from server.deps import RegistryDep, VehicleKeyDep, ViewerDep
from server.routes import BODY_ERROR_RESPONSES, ERROR_RESPONSES, Limit, Offset
from vertiakd import api
from vertiakd.api import API_PREFIX

router = APIRouter(prefix=f"{API_PREFIX}/vehicles", tags=["vehicles"])


@router.post(
    "", status_code=status.HTTP_201_CREATED, responses=BODY_ERROR_RESPONSES, summary="Register a vehicle"
)
def create_vehicle(registry: RegistryDep, key: VehicleKeyDep, body: api.VehicleCreate) -> api.Vehicle:
    """Needs the vehicle or admin scope. A vehicle key is bound to the vehicle it registers: it may then
    request priors for it and read it."""
    # An admin key acts for every vehicle already; a binding would mean nothing.
    bind_key = None if key.has_scope("admin") else key.id
    return vehicle_out(
        registry.create_vehicle(
            body.id, body.name, body.configuration, bind_key=bind_key, platform=body.platform
        )
    )


@router.get("", responses=ERROR_RESPONSES, summary="Vehicles in order of registration")
def list_vehicles(
    registry: RegistryDep, viewer: ViewerDep, limit: Limit = 100, offset: Offset = 0
) -> list[api.Vehicle]:
    """Every vehicle for an operator or admin key, those bound to it for a vehicle key. Always needs a
    key."""
    return [vehicle_out(v) for v in registry.list_vehicles(limit=limit, offset=offset, visible_to=viewer)]


@router.get("/{vehicle_id}", responses=ERROR_RESPONSES, summary="A vehicle and its prior requests")
def get_vehicle(
    registry: RegistryDep, viewer: ViewerDep, vehicle_id: str, priors_limit: Limit = 100
) -> api.VehicleDetail:
    """Any vehicle for an operator or admin key; for a vehicle key, one bound to it (404 otherwise, as
    for an unknown id), with every prior for it. Always needs a key."""
    vehicle = vehicle_out(registry.get_vehicle(vehicle_id, visible_to=viewer))
    # Every prior for a vehicle the key may read is the key's to read, whoever requested it.
    history = registry.list_priors(vehicle_id=vehicle_id, limit=priors_limit)
    return api.VehicleDetail(**dict(vehicle), priors=[prior_out(p) for p in history])
