"""The active-library pointer: which library the server serves, switching it (by version or rollback,
serialised across writers) and the history of its switches."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from fleet_registry import models as m
from fleet_registry.converters import activation_record, library_record
from fleet_registry.errors import Conflict
from fleet_registry.inputs import check_page
from fleet_registry.records import ActivationRecord, LibraryRecord
from fleet_registry.sessions import RegistryBase
from fleet_registry.versions import library_row


class ActiveLibraryMixin(RegistryBase):
    """The registry's active library."""

    def active_library(self) -> LibraryRecord | None:
        with self._read() as session:
            active = self._active_version(session)
            if active is None:
                return None
            return library_record(library_row(session, active), active)

    def set_active(self, version: str, *, actor: str | None = None) -> ActivationRecord:
        """Make ``version`` (or a unique prefix) the active library; a no-op if it already is."""
        race = "the active library was switched concurrently; retry"
        with self._writing(race) as session:
            return self._activate(session, library_row(session, version).version, actor)

    def rollback_active(self, *, actor: str | None = None) -> ActivationRecord:
        """Return to the library that was active before the current one; repeated calls walk further back."""
        with self._writing("the active library was switched concurrently; retry") as session:
            pointer = self._lock_pointer(session)
            current = None if pointer is None else session.get(m.LibraryActivation, pointer.activation_id)
            if pointer is None or current is None:
                raise Conflict("no library is active: nothing to roll back")
            if current.previous_id is None:
                raise Conflict(
                    f"library {current.library_version} was the first active one: nothing before it"
                )
            previous = session.get(m.LibraryActivation, current.previous_id)
            assert previous is not None  # a foreign key
            row = m.LibraryActivation(
                library_version=previous.library_version,
                previous_id=previous.previous_id,
                action="rollback",
                actor=actor,
            )
            session.add(row)
            session.flush()
            pointer.activation_id = row.id
            return activation_record(row)

    def activation_history(self, *, limit: int = 100, offset: int = 0) -> list[ActivationRecord]:
        """Switches of the active library, newest first."""
        check_page(limit, offset)
        query = (
            select(m.LibraryActivation).order_by(m.LibraryActivation.id.desc()).limit(limit).offset(offset)
        )
        with self._read() as session:
            return [activation_record(row) for row in session.scalars(query)]

    def count_activations(self) -> int:
        """How many switches of the active library there were (the total of :meth:`activation_history`)."""
        with self._read() as session:
            return int(session.scalar(select(func.count()).select_from(m.LibraryActivation)) or 0)

    def _active_version(self, session: Session) -> str | None:
        query = (
            select(m.LibraryActivation.library_version)
            .join(m.ActiveLibrary, m.ActiveLibrary.activation_id == m.LibraryActivation.id)
            .where(m.ActiveLibrary.id == 1)
        )
        return session.scalars(query).one_or_none()

    def _lock_pointer(self, session: Session) -> m.ActiveLibrary | None:
        # FOR UPDATE serialises switches on PostgreSQL; SQLite's BEGIN IMMEDIATE already has.
        return session.scalars(
            select(m.ActiveLibrary).where(m.ActiveLibrary.id == 1).with_for_update()
        ).one_or_none()

    def _activate(self, session: Session, version: str, actor: str | None) -> ActivationRecord:
        pointer = self._lock_pointer(session)
        current = None if pointer is None else session.get(m.LibraryActivation, pointer.activation_id)
        if current is not None and current.library_version == version:
            return activation_record(current)
        row = m.LibraryActivation(
            library_version=version,
            previous_id=None if current is None else current.id,
            action="activate",
            actor=actor,
        )
        session.add(row)
        session.flush()
        if pointer is None:
            session.add(m.ActiveLibrary(id=1, activation_id=row.id))
        else:
            pointer.activation_id = row.id
        session.flush()
        return activation_record(row)
