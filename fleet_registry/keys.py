"""API keys: their scopes, creation (only a token's sha256 is stored), authentication, revocation, and
the vehicles a vehicle key is bound to, which also decide what such a key may read elsewhere."""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from collections.abc import Iterable

from sqlalchemy import Select, select
from sqlalchemy.orm import Session

from fleet_registry import models as m
from fleet_registry.converters import key_record
from fleet_registry.errors import InvalidInput, NotFound
from fleet_registry.inputs import storable, text_field
from fleet_registry.records import ApiKeyRecord
from fleet_registry.sessions import RegistryBase

# admin: publish and switch libraries, and everything the others may; operator: read every vehicle and
# prior, write nothing; vehicle: register vehicles, request priors for and read the vehicles bound to it.
SCOPES = frozenset({"admin", "operator", "vehicle"})
API_KEY_PREFIX = "vak"  # tokens read vak_<12 hex id>_<secret>
_KEY_ID = re.compile(r"^[0-9a-f]{12}$")


def _hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def bound_ids(key_id: str) -> Select[str]:
    """The ids of the vehicles bound to a key, as a subquery."""
    return select(m.ApiKeyVehicle.vehicle_id).where(m.ApiKeyVehicle.api_key_id == key_id)


def has_binding(session: Session, key_id: str, vehicle_id: str) -> bool:
    return session.get(m.ApiKeyVehicle, (key_id, vehicle_id)) is not None


def bind(session: Session, key: m.ApiKey, vehicle_ids: Iterable[str]) -> None:
    """Bind the vehicles (each must exist) to a key with the vehicle scope, leaving existing bindings."""
    wanted = set(vehicle_ids)
    if wanted and "vehicle" not in key.scopes:
        raise InvalidInput("vehicles", f"key {key.id} has scopes {key.scopes}: only a vehicle key is bound")
    for vehicle_id in sorted(wanted):
        if session.get(m.Vehicle, storable("vehicle_id", vehicle_id)) is None:
            raise NotFound("vehicle", vehicle_id)
        if not has_binding(session, key.id, vehicle_id):
            session.add(m.ApiKeyVehicle(api_key_id=key.id, vehicle_id=vehicle_id))


class ApiKeysMixin(RegistryBase):
    """The registry's API keys."""

    def create_api_key(
        self, name: str, scopes: Iterable[str], vehicles: Iterable[str] = ()
    ) -> tuple[str, str]:
        """A new key with ``scopes`` (from SCOPES), bound to ``vehicles`` (which must exist; vehicle keys
        only): returns ``(key_id, token)``. Only the token's sha256 is stored, so the token can be shown
        this once and never again."""
        wanted = sorted(set(scopes))
        unknown = [s for s in wanted if s not in SCOPES]
        if not wanted or unknown:
            raise InvalidInput("scopes", f"{unknown or 'none given'}: choose from {sorted(SCOPES)}")
        key_id = secrets.token_hex(6)
        token = f"{API_KEY_PREFIX}_{key_id}_{secrets.token_urlsafe(32)}"  # 256 random bits
        row = m.ApiKey(
            id=key_id, name=text_field("name", name), secret_sha256=_hash_token(token), scopes=wanted
        )
        with self._writing("api key id collision; create it again") as session:
            session.add(row)
            session.flush()  # the key's row before the bindings that refer to it
            bind(session, row, vehicles)
        return key_id, token

    def bind_vehicle(self, key_id: str, vehicle_id: str) -> None:
        """Let the vehicle key ``key_id`` act for ``vehicle_id`` (both must exist); again, a no-op."""
        with self._writing("bound concurrently; bind again") as session:
            key = session.get(m.ApiKey, storable("key_id", key_id))
            if key is None:
                raise NotFound("api key", key_id)
            bind(session, key, [vehicle_id])

    def unbind_vehicle(self, key_id: str, vehicle_id: str) -> bool:
        """Stop ``key_id`` acting for ``vehicle_id``; False if it was not bound. Its past priors stay."""
        with self._write.begin() as session:
            row = session.get(
                m.ApiKeyVehicle, (storable("key_id", key_id), storable("vehicle_id", vehicle_id))
            )
            if row is not None:
                session.delete(row)
            return row is not None

    def is_bound(self, key_id: str, vehicle_id: str) -> bool:
        with self._read() as session:
            return has_binding(session, key_id, storable("vehicle_id", vehicle_id))

    def bound_vehicles(self, key_id: str) -> list[str]:
        """The ids of the vehicles bound to a key, sorted."""
        with self._read() as session:
            return sorted(session.scalars(bound_ids(storable("key_id", key_id))))

    def authenticate(self, token: str) -> ApiKeyRecord | None:
        """The key a token belongs to, or None if it is malformed, unknown, wrong or revoked."""
        parts = token.split("_", 2)
        if len(parts) != 3 or parts[0] != API_KEY_PREFIX or not _KEY_ID.match(parts[1]):
            return None
        with self._read() as session:
            row = session.get(m.ApiKey, parts[1])
        if row is None or not hmac.compare_digest(_hash_token(token), row.secret_sha256):
            return None
        return None if row.revoked_at is not None else key_record(row)

    def revoke_api_key(self, key_id: str) -> ApiKeyRecord:
        """Revoke a key (it authenticates no more); revoking twice keeps the first time."""
        with self._write.begin() as session:
            row = session.get(m.ApiKey, storable("key_id", key_id))
            if row is None:
                raise NotFound("api key", key_id)
            if row.revoked_at is None:
                row.revoked_at = m.utcnow()
            return key_record(row)

    def list_api_keys(self) -> list[ApiKeyRecord]:
        with self._read() as session:
            return [
                key_record(row) for row in session.scalars(select(m.ApiKey).order_by(m.ApiKey.created_at))
            ]
