"""The base of the registry's aggregates: its engine and artifact store, and the sessions their methods
open, a read session and a write transaction that takes SQLite's write lock up front."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy import Engine
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from fleet_registry.engine import IMMEDIATE
from fleet_registry.errors import Conflict
from fleet_registry.store import ArtifactStore


class RegistryBase:
    """What every aggregate of :class:`fleet_registry.Registry` works with: the engine, the store and
    their sessions."""

    def __init__(self, engine: Engine, store: ArtifactStore):
        self.engine = engine
        self.store = store
        self._read = sessionmaker(engine, expire_on_commit=False)
        self._write = sessionmaker(engine.execution_options(**IMMEDIATE), expire_on_commit=False)

    @contextmanager
    def _writing(self, race: str) -> Iterator[Session]:
        """A write transaction; a unique-key race lost to a concurrent writer becomes ``Conflict(race)``."""
        try:
            with self._write.begin() as session:
                yield session
        except IntegrityError as exc:
            raise Conflict(race) from exc
