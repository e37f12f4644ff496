"""``/v1/vehicles``: register vehicles, list them, one with its prior history."""

from __future__ import annotations

from fastapi import APIRouter, status

from server.convert import prior_out, vehicle_out
from server.deps import ReaderDep, RegisterKeyDep, RegistryDep
from server.routes import ERROR_RESPONSES, Limit, Offset
from vertiakd import api
from vertiakd.api import API_PREFIX

router = APIRouter(prefix=f"{API_PREFIX}/vehicles", tags=["vehicles"])


@router.post("", status_code=status.HTTP_201_CREATED, responses=ERROR_RESPONSES, summary="Register a vehicle")
def create_vehicle(registry: RegistryDep, _key: RegisterKeyDep, body: api.VehicleCreate) -> api.Vehicle:
    return vehicle_out(registry.create_vehicle(body.id, body.name, body.configuration))


@router.get("", responses=ERROR_RESPONSES, summary="Vehicles in order of registration")
def list_vehicles(
    registry: RegistryDep, _key: ReaderDep, limit: Limit = 100, offset: Offset = 0
) -> list[api.Vehicle]:
    return [vehicle_out(v) for v in registry.list_vehicles(limit=limit, offset=offset)]


@router.get("/{vehicle_id}", responses=ERROR_RESPONSES, summary="A vehicle and its prior requests")
def get_vehicle(
    registry: RegistryDep, _key: ReaderDep, vehicle_id: str, priors_limit: Limit = 100
) -> api.VehicleDetail:
    vehicle = vehicle_out(registry.get_vehicle(vehicle_id))
    history = registry.list_priors(vehicle_id=vehicle_id, limit=priors_limit)
    return api.VehicleDetail(**dict(vehicle), priors=[prior_out(p) for p in history])
