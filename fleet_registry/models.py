"""SQLAlchemy 2 models of the fleet registry. The schema is owned by the Alembic migrations in
``fleet_registry/migrations``; a test checks that they build exactly these tables.

Timestamps are stored in UTC and always read back timezone-aware. Large payloads (weights, arrays)
are not rows: ``library_artifacts`` names them by sha256 in the on-disk artifact store.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    CheckConstraint,
    DateTime,
    Dialect,
    Float,
    ForeignKey,
    Index,
    MetaData,
    String,
    TypeDecorator,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# Deterministic constraint names, identical on SQLite and PostgreSQL, so migrations can name them.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

SHA256_LEN = 64  # hex characters
VEHICLE_ID_LEN = 64
NAME_LEN = 200


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend (SQLite itself keeps no offset)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"refusing a naive datetime {value.isoformat()}: give it a timezone")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is not None and value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    # none_as_null: a Python None is SQL NULL, not the JSON text 'null'.
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        datetime: UTCDateTime(),
        dict[str, Any]: JSON(none_as_null=True),
        list[Any]: JSON(none_as_null=True),
    }


class Vehicle(Base):
    __tablename__ = "vehicles"
    __table_args__ = (
        # The configuration c = [mass_scale, tire_friction, spring_scale] is all there or all absent.
        CheckConstraint(
            "(mass_scale IS NULL AND tire_friction IS NULL AND spring_scale IS NULL) OR "
            "(mass_scale IS NOT NULL AND tire_friction IS NOT NULL AND spring_scale IS NOT NULL)",
            name="configuration_complete",
        ),
    )

    id: Mapped[str] = mapped_column(String(VEHICLE_ID_LEN), primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LEN))
    mass_scale: Mapped[float | None] = mapped_column(Float)
    tire_friction: Mapped[float | None] = mapped_column(Float)
    spring_scale: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    # Since revision 0004: its platform (e.g. "trailer"), where it has a name; None for the fleet's kind.
    platform: Mapped[str | None] = mapped_column(String(VEHICLE_ID_LEN))


class Library(Base):
    """One immutable library version, named by the bundle's content hash."""

    __tablename__ = "libraries"

    version: Mapped[str] = mapped_column(String(SHA256_LEN), primary_key=True)
    preset: Mapped[str] = mapped_column(String(NAME_LEN))
    config_digest: Mapped[str] = mapped_column(String(NAME_LEN))
    manifest: Mapped[dict[str, Any]]
    metrics: Mapped[dict[str, Any]]
    descriptors: Mapped[Any | None] = mapped_column(JSON(none_as_null=True))  # the bundle's descriptor table
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)


class LibraryArtifact(Base):
    """One file of a library's bundle, stored in the artifact store under its sha256."""

    __tablename__ = "library_artifacts"

    library_version: Mapped[str] = mapped_column(
        ForeignKey("libraries.version", ondelete="CASCADE"), primary_key=True
    )
    name: Mapped[str] = mapped_column(String(NAME_LEN), primary_key=True)
    sha256: Mapped[str] = mapped_column(String(SHA256_LEN), index=True)
    bytes: Mapped[int] = mapped_column(BigInteger)


class LibraryActivation(Base):
    """History of the active library: one row per switch. ``previous_id`` is the activation that a
    rollback returns to, so repeated rollbacks walk back through the versions that were active."""

    __tablename__ = "library_activations"
    __table_args__ = (CheckConstraint("action IN ('activate', 'rollback')", name="action"),)

    id: Mapped[int] = mapped_column(primary_key=True, autoincrement=True)
    library_version: Mapped[str] = mapped_column(ForeignKey("libraries.version"))
    previous_id: Mapped[int | None] = mapped_column(ForeignKey("library_activations.id"))
    action: Mapped[str] = mapped_column(String(16))
    actor: Mapped[str | None] = mapped_column(String(NAME_LEN))
    activated_at: Mapped[datetime] = mapped_column(default=utcnow)


class ActiveLibrary(Base):
    """The active-library pointer: at most one row (id = 1), moved by a single UPDATE."""

    __tablename__ = "active_library"
    __table_args__ = (CheckConstraint("id = 1", name="singleton"),)

    id: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    activation_id: Mapped[int] = mapped_column(ForeignKey("library_activations.id"))


class ApiKey(Base):
    """An API key: only the sha256 of the token is kept; ``id`` is the token's public prefix."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LEN))
    secret_sha256: Mapped[str] = mapped_column(String(SHA256_LEN))
    scopes: Mapped[list[Any]]
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None]


class ApiKeyVehicle(Base):
    """A vehicle a vehicle key acts for: it requests priors for it and reads its history (admin and
    operator keys need no binding)."""

    __tablename__ = "api_key_vehicles"

    api_key_id: Mapped[str] = mapped_column(ForeignKey("api_keys.id", ondelete="CASCADE"), primary_key=True)
    vehicle_id: Mapped[str] = mapped_column(ForeignKey("vehicles.id", ondelete="CASCADE"), primary_key=True)


class PriorRequest(Base):
    """One ``alpha_prior`` served. Descriptor lists are aligned: ``swd[i]`` and ``weights[i]`` belong
    to ``descriptor_ids[i]`` (ranked best first); ``retained`` is the subset that formed the prior."""

    __tablename__ = "prior_requests"
    __table_args__ = (Index("ix_prior_requests_vehicle_created", "vehicle_id", "created_at"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow, index=True)
    api_key_id: Mapped[str | None] = mapped_column(ForeignKey("api_keys.id"))
    requested_by: Mapped[str | None] = mapped_column(String(NAME_LEN))
    vehicle_id: Mapped[str | None] = mapped_column(ForeignKey("vehicles.id"))
    library_version: Mapped[str] = mapped_column(ForeignKey("libraries.version"))
    conditional: Mapped[bool]
    configuration: Mapped[list[Any] | None]  # [mass_scale, tire_friction, spring_scale] when given
    descriptor_ids: Mapped[list[Any]]
    swd: Mapped[list[Any]]
    weights: Mapped[list[Any]]
    retained: Mapped[list[Any]]
    alpha_prior: Mapped[list[Any]]
    latency_ms: Mapped[float] = mapped_column(Float)  # ms, server-side compute time of the prior
    warnings: Mapped[list[Any]]
    ood: Mapped[bool]  # the new vehicle's embeddings lie far from every descriptor
    # Since revision 0003 (None in older rows): the OOD score against its threshold, the request's
    # phases (ms) and the log's window embeddings in the library's first two PCA coordinates.
    ood_score: Mapped[float | None] = mapped_column(Float)
    ood_threshold: Mapped[float | None] = mapped_column(Float)
    phases_ms: Mapped[dict[str, Any] | None]
    latent: Mapped[list[Any] | None] = mapped_column(deferred=True)  # read by Registry.prior_latent only
    # Since revision 0004: the platform the log or the registered vehicle names.
    platform: Mapped[str | None] = mapped_column(String(VEHICLE_ID_LEN))
