"""Vehicles: registering one (bound to the vehicle key that registers it, when one does) and reading
them, all of them or those bound to a key."""

from __future__ import annotations

from sqlalchemy import select

from fleet_registry import models as m
from fleet_registry.converters import vehicle_record
from fleet_registry.errors import Conflict, InvalidInput, NotFound
from fleet_registry.inputs import check_page, storable, text_field
from fleet_registry.keys import bind, bound_ids, has_binding
from fleet_registry.records import VehicleRecord
from fleet_registry.sessions import RegistryBase
from vertiakd.config import CONFIG_FIELDS, VEHICLE_ID_RULE, VehicleConfig, is_vehicle_id


class VehiclesMixin(RegistryBase):
    """The registry's vehicles."""

    def create_vehicle(
        self,
        vehicle_id: str,
        name: str,
        configuration: VehicleConfig | None = None,
        *,
        bind_key: str | None = None,
        platform: str | None = None,
    ) -> VehicleRecord:
        """Register a vehicle (bound to the vehicle key ``bind_key`` in the same transaction, when given);
        ``vehicle_id`` and ``platform`` (its kind, e.g. "trailer"; None: the fleet's) are URL-safe:
        letters, digits, '.', '_', '-' (64 at most)."""
        for field, value in (("vehicle_id", vehicle_id), ("platform", platform)):
            if value is not None and not is_vehicle_id(value):
                raise InvalidInput(field, f"{value!r} must be {VEHICLE_ID_RULE}")
        values = dict.fromkeys(CONFIG_FIELDS) if configuration is None else configuration.model_dump()
        row = m.Vehicle(id=vehicle_id, name=text_field("name", name), platform=platform, **values)
        duplicate = f"vehicle {vehicle_id!r} already exists"
        with self._writing(duplicate) as session:
            if session.get(m.Vehicle, vehicle_id) is not None:
                raise Conflict(duplicate)
            session.add(row)
            if bind_key is not None:
                session.flush()  # the vehicle's row before the binding that refers to it
                key = session.get(m.ApiKey, bind_key)
                if key is None:
                    raise NotFound("api key", bind_key)
                bind(session, key, [vehicle_id])
        return vehicle_record(row)

    def get_vehicle(self, vehicle_id: str, *, visible_to: str | None = None) -> VehicleRecord:
        """A vehicle; with ``visible_to`` (a key id), NotFound unless it is bound to that key, as if it
        did not exist."""
        with self._read() as session:
            row = session.get(m.Vehicle, storable("vehicle_id", vehicle_id))
            if row is None or (visible_to is not None and not has_binding(session, visible_to, vehicle_id)):
                raise NotFound("vehicle", vehicle_id)
            return vehicle_record(row)

    def list_vehicles(
        self, *, limit: int = 100, offset: int = 0, visible_to: str | None = None
    ) -> list[VehicleRecord]:
        """Vehicles in order of registration; with ``visible_to`` (a key id), those bound to that key."""
        check_page(limit, offset)
        query = select(m.Vehicle)
        if visible_to is not None:
            query = query.where(m.Vehicle.id.in_(bound_ids(visible_to)))
        query = query.order_by(m.Vehicle.created_at, m.Vehicle.id).limit(limit).offset(offset)
        with self._read() as session:
            return [vehicle_record(row) for row in session.scalars(query)]
