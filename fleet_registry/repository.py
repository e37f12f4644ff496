"""The repository API of the fleet registry: vehicles, library versions and the active library,
bundle artifacts, prior requests and API keys. The server uses only this module and ``records``.
``Registry`` composes one class per aggregate, each in its module: ``vehicles``, ``libraries``,
``active`` (the active-library pointer), ``priors`` and ``keys``.

``open_registry(url, artifact_dir)`` connects and upgrades the schema to the newest Alembic revision
(``fleet_registry.engine``). SQLite (the default) gets WAL mode, foreign keys and write transactions
that take the write lock up front (``BEGIN IMMEDIATE``), so concurrent writers queue (up to
``SQLITE_BUSY_TIMEOUT_S``) instead of failing; PostgreSQL is chosen by URL
(``postgresql+psycopg://user@host:5432/db``).

Every method runs in its own transaction and returns detached records (``fleet_registry.records``).
Errors: ``NotFound``, ``Conflict``, ``InvalidInput`` (``fleet_registry.errors``), ``BundleError`` for
a bundle that fails verification, ``CorruptArtifactError`` for a stored blob that no longer matches.
"""

from __future__ import annotations

import os

from fleet_registry import defaults
from fleet_registry.active import ActiveLibraryMixin
from fleet_registry.engine import alembic_config, create_registry_engine, migrate
from fleet_registry.inputs import MAX_OFFSET
from fleet_registry.keys import SCOPES, ApiKeysMixin
from fleet_registry.libraries import LibrariesMixin
from fleet_registry.priors import PriorsMixin
from fleet_registry.store import ArtifactStore
from fleet_registry.vehicles import VehiclesMixin
from vertiakd.bundle import DESCRIPTOR_DOCUMENT

__all__ = [
    "DESCRIPTOR_DOCUMENT",
    "MAX_OFFSET",
    "SCOPES",
    "Registry",
    "alembic_config",
    "create_registry_engine",
    "migrate",
    "open_registry",
]


class Registry(VehiclesMixin, LibrariesMixin, ActiveLibraryMixin, PriorsMixin, ApiKeysMixin):
    """The fleet registry over a SQLAlchemy engine and an artifact store. Thread-safe: share one."""

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> Registry:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def open_registry(
    url: str | None = None, artifact_dir: str | os.PathLike[str] | None = None, *, upgrade: bool = True
) -> Registry:
    """Open the registry at ``url`` with blobs under ``artifact_dir`` (defaults: ``fleet_registry.defaults``)
    and, unless ``upgrade`` is False, migrate its schema to head."""
    engine = create_registry_engine(defaults.registry_url(url))
    if upgrade:
        migrate(engine)
    return Registry(engine, ArtifactStore(defaults.artifact_dir(artifact_dir)))
