"""The repository API of the fleet registry: vehicles, library versions and the active library,
bundle artifacts, prior requests and API keys. The server uses only this module and ``records``.

``open_registry(url, artifact_dir)`` connects and upgrades the schema to the newest Alembic revision.
SQLite (the default) gets WAL mode, foreign keys and write transactions that take the write lock up
front (``BEGIN IMMEDIATE``), so concurrent writers queue (up to ``SQLITE_BUSY_TIMEOUT_S``) instead of
failing; PostgreSQL is chosen by URL (``postgresql+psycopg://user@host:5432/db``).

Every method runs in its own transaction and returns detached records (``fleet_registry.records``).
Errors: ``NotFound``, ``Conflict``, ``InvalidInput`` (``fleet_registry.errors``), ``BundleError`` for
a bundle that fails verification, ``CorruptArtifactError`` for a stored blob that no longer matches.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import secrets
import shutil
import tempfile
import uuid
from collections.abc import Collection, Iterable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import numpy as np
from alembic import command
from alembic.config import Config as AlembicConfig
from sqlalchemy import Connection, Engine, Select, create_engine, event, or_, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from fleet_registry import defaults
from fleet_registry import models as m
from fleet_registry.errors import Conflict, CorruptArtifactError, InvalidInput, NotFound
from fleet_registry.records import (
    ActivationRecord,
    ApiKeyRecord,
    BundleFiles,
    LibraryRecord,
    NewPrior,
    PriorRecord,
    Published,
    VehicleRecord,
)
from fleet_registry.store import ArtifactStore
from vertiakd.bundle import (
    DESCRIPTOR_DOCUMENT,
    MANIFEST,
    Bundle,
    BundleError,
    BundleManifest,
    check_file_name,
)
from vertiakd.config import CONFIG_FIELDS, VehicleConfig, is_vehicle_id

# admin: publish and switch libraries, and everything the others may; operator: read every vehicle and
# prior, write nothing; vehicle: register vehicles, request priors for and read the vehicles bound to it.
SCOPES = frozenset({"admin", "operator", "vehicle"})
API_KEY_PREFIX = "vak"  # tokens read vak_<12 hex id>_<secret>
SQLITE_BUSY_TIMEOUT_S = 30.0  # s, how long a SQLite writer waits for the write lock
# The largest offset of a listing: far more rows than a registry holds, and inside the 64-bit integer
# that SQLite and PostgreSQL bind (a larger one overflowed there).
MAX_OFFSET = 2**31 - 1

_MIGRATIONS = Path(__file__).parent / "migrations"
_PG_MIGRATION_LOCK = 7_261_001  # an arbitrary advisory lock id: one process migrates at a time
_KEY_ID = re.compile(r"^[0-9a-f]{12}$")
_HEX = re.compile(r"^[0-9a-f]+$")
_MIN_PREFIX = 8  # hex characters that may stand for a library version
_IMMEDIATE = {"sqlite_begin": "IMMEDIATE"}


def _sqlite_on_connect(dbapi_connection: Any, _record: Any) -> None:
    # Hand transaction control to SQLAlchemy (the "begin" hook below); pysqlite would otherwise
    # begin only at the first write, outside the reads that decided it.
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    # WAL's recommended level: no fsync per commit (one per checkpoint), so a prior request's record
    # costs no disk flush. The file stays consistent on any crash; a power cut may lose the last commits.
    cursor.execute("PRAGMA synchronous=NORMAL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.close()


def _sqlite_on_begin(connection: Connection) -> None:
    mode = connection.get_execution_options().get("sqlite_begin", "DEFERRED")
    connection.exec_driver_sql(f"BEGIN {mode}")


def create_registry_engine(url: str) -> Engine:
    """An engine for ``sqlite:///FILE`` (parent folders created) or ``postgresql+psycopg://...``."""
    try:
        sa_url = make_url(url)
    except Exception as exc:
        raise InvalidInput("registry_url", f"{url!r} is not a database URL: {exc}") from exc
    backend = sa_url.get_backend_name()
    if backend == "sqlite":
        if not sa_url.database or sa_url.database == ":memory:":
            raise InvalidInput(
                "registry_url", "SQLite needs a file (sqlite:///path/registry.db), not an in-memory database"
            )
        Path(sa_url.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            sa_url, connect_args={"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_S}
        )
        event.listen(engine, "connect", _sqlite_on_connect)
        event.listen(engine, "begin", _sqlite_on_begin)
        return engine
    if backend == "postgresql":
        return create_engine(sa_url, pool_pre_ping=True)
    raise InvalidInput(
        "registry_url", f"unsupported database {backend!r}: use sqlite:///FILE or postgresql+psycopg://..."
    )


def alembic_config() -> AlembicConfig:
    config = AlembicConfig()
    config.set_main_option("script_location", str(_MIGRATIONS))
    return config


def migrate(engine: Engine) -> None:
    """Upgrade the schema to the newest revision; safe when several server workers start at once."""
    config = alembic_config()
    with engine.execution_options(**_IMMEDIATE).begin() as connection:
        if connection.dialect.name == "postgresql":
            connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _PG_MIGRATION_LOCK})
        config.attributes["connection"] = connection
        command.upgrade(config, "head")


def open_registry(
    url: str | None = None, artifact_dir: str | os.PathLike[str] | None = None, *, upgrade: bool = True
) -> Registry:
    """Open the registry at ``url`` with blobs under ``artifact_dir`` (defaults: ``fleet_registry.defaults``)
    and, unless ``upgrade`` is False, migrate its schema to head."""
    engine = create_registry_engine(defaults.registry_url(url))
    if upgrade:
        migrate(engine)
    return Registry(engine, ArtifactStore(defaults.artifact_dir(artifact_dir)))


def _hash_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def _storable(field: str, value: str, max_len: int | None = None) -> str:
    """``value`` if every backend can store it in a column of ``max_len`` characters and compare it:
    PostgreSQL refuses any text holding a NUL and any longer than its column, SQLite neither."""
    if "\x00" in value:
        raise InvalidInput(field, "must not contain NUL characters")
    if max_len is not None and len(value) > max_len:
        raise InvalidInput(field, f"must be at most {max_len} characters, got {len(value)}")
    return value


def _text_field(field: str, value: str) -> str:
    value = value.strip()
    if not value or len(value) > m.NAME_LEN:
        raise InvalidInput(field, f"must be 1 to {m.NAME_LEN} characters, got {len(value)}")
    return _storable(field, value)


def _page(limit: int, offset: int) -> None:
    if not 1 <= limit <= 1000:
        raise InvalidInput("limit", f"{limit} must be in [1, 1000]")
    if not 0 <= offset <= MAX_OFFSET:
        raise InvalidInput("offset", f"{offset} must be in [0, {MAX_OFFSET}]")


def _vehicle_record(row: m.Vehicle) -> VehicleRecord:
    values = (row.mass_scale, row.tire_friction, row.spring_scale)  # all set or all NULL (a check)
    configuration = None if values[0] is None else VehicleConfig.from_array(np.array(values, dtype=float))
    return VehicleRecord(id=row.id, name=row.name, configuration=configuration, created_at=row.created_at)


def _library_record(row: m.Library, active_version: str | None) -> LibraryRecord:
    return LibraryRecord(
        version=row.version,
        preset=row.preset,
        config_digest=row.config_digest,
        manifest=BundleManifest.model_validate(row.manifest),
        metrics=row.metrics,
        descriptors=row.descriptors,
        created_at=row.created_at,
        active=row.version == active_version,
    )


def _activation_record(row: m.LibraryActivation) -> ActivationRecord:
    return ActivationRecord(
        id=row.id,
        library_version=row.library_version,
        action=row.action,
        actor=row.actor,
        activated_at=row.activated_at,
    )


def _key_record(row: m.ApiKey) -> ApiKeyRecord:
    return ApiKeyRecord(
        id=row.id,
        name=row.name,
        scopes=tuple(row.scopes),
        created_at=row.created_at,
        revoked_at=row.revoked_at,
    )


def _prior_record(row: m.PriorRequest) -> PriorRecord:
    return PriorRecord(
        id=row.id,
        created_at=row.created_at,
        library_version=row.library_version,
        conditional=row.conditional,
        descriptor_ids=tuple(row.descriptor_ids),
        swd=tuple(row.swd),
        weights=tuple(row.weights),
        retained=tuple(row.retained),
        alpha_prior=tuple(row.alpha_prior),
        latency_ms=row.latency_ms,
        vehicle_id=row.vehicle_id,
        configuration=None if row.configuration is None else VehicleConfig.from_array(row.configuration),
        warnings=tuple(row.warnings),
        ood=row.ood,
        api_key_id=row.api_key_id,
        requested_by=row.requested_by,
    )


def _file_name(artifact: m.LibraryArtifact) -> str:
    """The artifact's bundle file name. Versions before names were checked stored any name a manifest
    gave, such as ``/etc/x`` or ``../x``, which exporting would write outside the bundle: refused."""
    try:
        return check_file_name(artifact.name)
    except BundleError as exc:
        raise CorruptArtifactError(
            artifact.sha256,
            f"library {artifact.library_version}: {exc}; stored before file names were checked, never "
            "exported or served: publish a bundle without it",
        ) from None


def _bound(key_id: str) -> Select[str]:
    """The ids of the vehicles bound to a key, as a subquery."""
    return select(m.ApiKeyVehicle.vehicle_id).where(m.ApiKeyVehicle.api_key_id == key_id)


def _is_bound(session: Session, key_id: str, vehicle_id: str) -> bool:
    return session.get(m.ApiKeyVehicle, (key_id, vehicle_id)) is not None


def _bind(session: Session, key: m.ApiKey, vehicle_ids: Iterable[str]) -> None:
    """Bind the vehicles (each must exist) to a key with the vehicle scope, leaving existing bindings."""
    wanted = set(vehicle_ids)
    if wanted and "vehicle" not in key.scopes:
        raise InvalidInput("vehicles", f"key {key.id} has scopes {key.scopes}: only a vehicle key is bound")
    for vehicle_id in sorted(wanted):
        if session.get(m.Vehicle, _storable("vehicle_id", vehicle_id)) is None:
            raise NotFound("vehicle", vehicle_id)
        if not _is_bound(session, key.id, vehicle_id):
            session.add(m.ApiKeyVehicle(api_key_id=key.id, vehicle_id=vehicle_id))


def _descriptor_table(bundle: Bundle) -> Any | None:
    if f"{DESCRIPTOR_DOCUMENT}.json" not in bundle.manifest.files:
        return None
    try:
        return bundle.document(DESCRIPTOR_DOCUMENT)
    except RecursionError:  # json.loads recurses once per nesting level
        raise InvalidInput(f"{DESCRIPTOR_DOCUMENT}.json", "nests its JSON too deeply") from None


def _strict_json(field: str, document: Any) -> None:
    """Refuse NaN and Infinity, which Python's json reads and writes and PostgreSQL's json refuses."""
    try:
        json.dumps(document, allow_nan=False)
    except ValueError as exc:
        raise InvalidInput(field, f"is not strict JSON: {exc}") from None


class Registry:
    """The fleet registry over a SQLAlchemy engine and an artifact store. Thread-safe: share one."""

    def __init__(self, engine: Engine, store: ArtifactStore):
        self.engine = engine
        self.store = store
        self._read = sessionmaker(engine, expire_on_commit=False)
        self._write = sessionmaker(engine.execution_options(**_IMMEDIATE), expire_on_commit=False)

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> Registry:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    @contextmanager
    def _writing(self, race: str) -> Iterator[Session]:
        """A write transaction; a unique-key race lost to a concurrent writer becomes ``Conflict(race)``."""
        try:
            with self._write.begin() as session:
                yield session
        except IntegrityError as exc:
            raise Conflict(race) from exc

    # --- vehicles ---------------------------------------------------------------------------

    def create_vehicle(
        self,
        vehicle_id: str,
        name: str,
        configuration: VehicleConfig | None = None,
        *,
        bind_key: str | None = None,
    ) -> VehicleRecord:
        """Register a vehicle (bound to the vehicle key ``bind_key`` in the same transaction, when given);
        ``vehicle_id`` is URL-safe: letters, digits, '.', '_', '-' (64 at most)."""
        if not is_vehicle_id(vehicle_id):
            raise InvalidInput(
                "vehicle_id", f"{vehicle_id!r} must be 1-64 of A-Z a-z 0-9 . _ - starting alphanumeric"
            )
        values = dict.fromkeys(CONFIG_FIELDS) if configuration is None else configuration.model_dump()
        row = m.Vehicle(id=vehicle_id, name=_text_field("name", name), **values)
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
                _bind(session, key, [vehicle_id])
        return _vehicle_record(row)

    def get_vehicle(self, vehicle_id: str, *, visible_to: str | None = None) -> VehicleRecord:
        """A vehicle; with ``visible_to`` (a key id), NotFound unless it is bound to that key, as if it
        did not exist."""
        with self._read() as session:
            row = session.get(m.Vehicle, _storable("vehicle_id", vehicle_id))
            if row is None or (visible_to is not None and not _is_bound(session, visible_to, vehicle_id)):
                raise NotFound("vehicle", vehicle_id)
            return _vehicle_record(row)

    def list_vehicles(
        self, *, limit: int = 100, offset: int = 0, visible_to: str | None = None
    ) -> list[VehicleRecord]:
        """Vehicles in order of registration; with ``visible_to`` (a key id), those bound to that key."""
        _page(limit, offset)
        query = select(m.Vehicle)
        if visible_to is not None:
            query = query.where(m.Vehicle.id.in_(_bound(visible_to)))
        query = query.order_by(m.Vehicle.created_at, m.Vehicle.id).limit(limit).offset(offset)
        with self._read() as session:
            return [_vehicle_record(row) for row in session.scalars(query)]

    # --- libraries ----------------------------------------------------------------------------

    def publish_library(
        self, bundle_dir: str | os.PathLike[str], *, activate: bool = False, actor: str | None = None
    ) -> Published:
        """Verify the bundle at ``bundle_dir``, store every file it lists and add the library version,
        its artifacts and (with ``activate``) the activation in one transaction.

        Idempotent: a version already present is left as it is (its first provenance and metrics kept;
        the version hashes the files, so the content is the same) and ``created`` is False; its blobs
        are re-put, which repairs any that were corrupted. A publish that fails leaves no row, and removes
        the blobs it stored unless another publish is under way (which may share them): then
        :meth:`collect_garbage` does, as it does for a publish that was killed.
        """
        bundle = Bundle.open(bundle_dir)
        manifest = bundle.manifest
        _storable("manifest.preset", manifest.preset, m.NAME_LEN)
        _storable("manifest.config_digest", manifest.config_digest, m.NAME_LEN)
        descriptors = _descriptor_table(bundle)
        _strict_json("manifest.metrics", manifest.metrics)
        _strict_json("manifest.provenance", manifest.provenance)
        _strict_json(f"{DESCRIPTOR_DOCUMENT}.json", descriptors)
        race = f"library {manifest.version} was published concurrently"

        def publish() -> Published:
            with self._writing(race) as session:
                row = session.get(m.Library, manifest.version)
                created = row is None
                if row is None:
                    row = m.Library(
                        version=manifest.version,
                        preset=manifest.preset,
                        config_digest=manifest.config_digest,
                        manifest=manifest.model_dump(mode="json"),
                        metrics=manifest.metrics,
                        descriptors=descriptors,
                    )
                    session.add(row)
                    session.flush()
                    for name, entry in sorted(manifest.files.items()):
                        session.add(
                            m.LibraryArtifact(
                                library_version=manifest.version,
                                name=name,
                                sha256=entry.sha256,
                                bytes=entry.bytes,
                            )
                        )
                    session.flush()
                if activate:
                    self._activate(session, manifest.version, actor)
                return Published(library=_library_record(row, self._active_version(session)), created=created)

        try:
            with self.store.locked(exclusive=False):  # the blobs are unreferenced until the commit
                for name in manifest.files:
                    self.store.put(bundle.file_bytes(name))
                try:
                    return publish()
                except Conflict:  # a concurrent publish or switch won a unique-key race
                    return publish()  # a retry sees its rows
        except BaseException:
            # Best effort: the publish's own error is the one to raise; collect_garbage removes the rest.
            with suppress(Exception):
                self._remove_unreferenced({entry.sha256 for entry in manifest.files.values()}, wait=False)
            raise

    def collect_garbage(self, *, dry_run: bool = False) -> list[tuple[str, int]]:
        """Remove (unless ``dry_run``) every blob no library refers to, left by publishes that failed
        while another was under way or were killed; returns each one's sha256 and size in bytes.
        Publishes wait meanwhile, so none of the blobs a publish has stored but not committed goes."""
        return self._remove_unreferenced(None, dry_run=dry_run)

    def _remove_unreferenced(
        self, candidates: Collection[str] | None, *, wait: bool = True, dry_run: bool = False
    ) -> list[tuple[str, int]]:
        """Remove those of ``candidates`` (None: all blobs) that no library refers to, holding the store's
        lock exclusively; without ``wait``, nothing when a publish holds it."""
        with self.store.locked(exclusive=True, wait=wait) as held:
            if not held:
                return []
            with self._read() as session:
                referenced = set(session.scalars(select(m.LibraryArtifact.sha256).distinct()))
            orphans = [
                (sha256, size)
                for sha256, size in self.store.blobs()
                if sha256 not in referenced and (candidates is None or sha256 in candidates)
            ]
            if not dry_run:
                for sha256, _size in orphans:
                    self.store.remove(sha256)
        return orphans

    def get_library(self, version: str) -> LibraryRecord:
        """A library by its version or a unique prefix of it (8 hex characters at least)."""
        with self._read() as session:
            return _library_record(self._library_row(session, version), self._active_version(session))

    def list_libraries(self, *, limit: int = 100, offset: int = 0) -> list[LibraryRecord]:
        """Libraries, newest first."""
        _page(limit, offset)
        query = (
            select(m.Library)
            .order_by(m.Library.created_at.desc(), m.Library.version)
            .limit(limit)
            .offset(offset)
        )
        with self._read() as session:
            active = self._active_version(session)
            return [_library_record(row, active) for row in session.scalars(query)]

    def active_library(self) -> LibraryRecord | None:
        with self._read() as session:
            active = self._active_version(session)
            if active is None:
                return None
            return _library_record(self._library_row(session, active), active)

    def set_active(self, version: str, *, actor: str | None = None) -> ActivationRecord:
        """Make ``version`` (or a unique prefix) the active library; a no-op if it already is."""
        race = "the active library was switched concurrently; retry"
        with self._writing(race) as session:
            return self._activate(session, self._library_row(session, version).version, actor)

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
            return _activation_record(row)

    def activation_history(self, *, limit: int = 100) -> list[ActivationRecord]:
        """Switches of the active library, newest first."""
        _page(limit, 0)
        query = select(m.LibraryActivation).order_by(m.LibraryActivation.id.desc()).limit(limit)
        with self._read() as session:
            return [_activation_record(row) for row in session.scalars(query)]

    def bundle_files(self, version: str) -> BundleFiles:
        """The manifest and the verified bytes of every file of a library (``CorruptArtifactError``
        if a blob is missing or altered: nothing is returned then)."""
        with self._read() as session:
            row = self._library_row(session, version)
            artifacts = session.scalars(
                select(m.LibraryArtifact).where(m.LibraryArtifact.library_version == row.version)
            ).all()
            manifest = BundleManifest.model_validate(row.manifest)
        return BundleFiles(
            manifest=manifest, files={_file_name(a): self.store.get(a.sha256) for a in artifacts}
        )

    def export_bundle(self, version: str, dest: str | os.PathLike[str]) -> Path:
        """Write a library back as a bundle directory ``dest`` (which must not exist), atomically;
        ``vertiakd.bundle.Bundle.open(dest)`` reads it."""
        target = Path(dest)
        if target.exists():
            raise InvalidInput("dest", f"{target} already exists")
        files = self.bundle_files(version)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}."))
        try:
            for name, data in files.files.items():
                (tmp / name).write_bytes(data)
            (tmp / MANIFEST).write_text(files.manifest.model_dump_json(indent=1))
            tmp.rename(target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return target

    def _library_row(self, session: Session, version: str) -> m.Library:
        row = session.get(m.Library, _storable("version", version))
        if row is not None:
            return row
        if _MIN_PREFIX <= len(version) < m.SHA256_LEN and _HEX.match(version):
            query = select(m.Library).where(m.Library.version.startswith(version)).limit(2)
            rows = session.scalars(query).all()
            if len(rows) == 1:
                return rows[0]
            if rows:
                raise Conflict(f"library version prefix {version!r} is ambiguous: give more characters")
        raise NotFound("library", version)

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
            return _activation_record(current)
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
        return _activation_record(row)

    # --- prior requests -----------------------------------------------------------------------

    def record_prior(self, prior: NewPrior) -> PriorRecord:
        """Store a served prior; its library, vehicle and API key (when given) must exist.

        The foreign keys check them in the insert itself; the references are looked up only when it
        fails, to name the missing one (looking them up first doubled the cost of every request's record).
        """
        row = m.PriorRequest(
            id=uuid.uuid4().hex,
            api_key_id=prior.api_key_id,
            requested_by=prior.requested_by,
            vehicle_id=prior.vehicle_id,
            library_version=prior.library_version,
            conditional=prior.conditional,
            configuration=None if prior.configuration is None else prior.configuration.as_array().tolist(),
            descriptor_ids=list(prior.descriptor_ids),
            swd=list(prior.swd),
            weights=list(prior.weights),
            retained=list(prior.retained),
            alpha_prior=list(prior.alpha_prior),
            latency_ms=prior.latency_ms,
            warnings=list(prior.warnings),
            ood=prior.ood,
        )
        try:
            with self._write.begin() as session:
                session.add(row)
                session.flush()
                return _prior_record(row)
        except IntegrityError:
            self._raise_missing_reference(prior)
            raise

    def _raise_missing_reference(self, prior: NewPrior) -> None:
        """NotFound for the first reference of ``prior`` that names no stored row."""
        references = (
            ("library", m.Library, prior.library_version),
            ("vehicle", m.Vehicle, prior.vehicle_id),
            ("api key", m.ApiKey, prior.api_key_id),
        )
        with self._read() as session:
            for what, model, key in references:
                if key is not None and session.get(model, key) is None:
                    raise NotFound(what, key)

    def get_prior(self, request_id: str, *, visible_to: str | None = None) -> PriorRecord:
        """A prior request; with ``visible_to`` (a key id), NotFound unless that key made it or it is
        for a vehicle bound to that key, as if it did not exist."""
        with self._read() as session:
            row = session.get(m.PriorRequest, _storable("request_id", request_id))
            if row is None or not (
                visible_to is None
                or row.api_key_id == visible_to
                or (row.vehicle_id is not None and _is_bound(session, visible_to, row.vehicle_id))
            ):
                raise NotFound("prior request", request_id)
            return _prior_record(row)

    def list_priors(
        self,
        *,
        vehicle_id: str | None = None,
        limit: int = 100,
        offset: int = 0,
        visible_to: str | None = None,
    ) -> list[PriorRecord]:
        """Prior requests, newest first; with ``vehicle_id``, that vehicle's history (NotFound if unknown).
        With ``visible_to`` (a key id): those that key made or that are for vehicles bound to it, and a
        ``vehicle_id`` not bound to it is NotFound."""
        _page(limit, offset)
        query = select(m.PriorRequest)
        with self._read() as session:
            if vehicle_id is not None:
                if session.get(m.Vehicle, _storable("vehicle_id", vehicle_id)) is None or (
                    visible_to is not None and not _is_bound(session, visible_to, vehicle_id)
                ):
                    raise NotFound("vehicle", vehicle_id)
                # A bound vehicle's whole history is the key's to read, whoever requested it.
                query = query.where(m.PriorRequest.vehicle_id == vehicle_id)
            elif visible_to is not None:
                query = query.where(
                    or_(
                        m.PriorRequest.api_key_id == visible_to,
                        m.PriorRequest.vehicle_id.in_(_bound(visible_to)),
                    )
                )
            query = (
                query.order_by(m.PriorRequest.created_at.desc(), m.PriorRequest.id)
                .limit(limit)
                .offset(offset)
            )
            return [_prior_record(row) for row in session.scalars(query)]

    # --- API keys -----------------------------------------------------------------------------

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
            id=key_id, name=_text_field("name", name), secret_sha256=_hash_token(token), scopes=wanted
        )
        with self._writing("api key id collision; create it again") as session:
            session.add(row)
            session.flush()  # the key's row before the bindings that refer to it
            _bind(session, row, vehicles)
        return key_id, token

    def bind_vehicle(self, key_id: str, vehicle_id: str) -> None:
        """Let the vehicle key ``key_id`` act for ``vehicle_id`` (both must exist); again, a no-op."""
        with self._writing("bound concurrently; bind again") as session:
            key = session.get(m.ApiKey, _storable("key_id", key_id))
            if key is None:
                raise NotFound("api key", key_id)
            _bind(session, key, [vehicle_id])

    def unbind_vehicle(self, key_id: str, vehicle_id: str) -> bool:
        """Stop ``key_id`` acting for ``vehicle_id``; False if it was not bound. Its past priors stay."""
        with self._write.begin() as session:
            row = session.get(
                m.ApiKeyVehicle, (_storable("key_id", key_id), _storable("vehicle_id", vehicle_id))
            )
            if row is not None:
                session.delete(row)
            return row is not None

    def is_bound(self, key_id: str, vehicle_id: str) -> bool:
        with self._read() as session:
            return _is_bound(session, key_id, _storable("vehicle_id", vehicle_id))

    def bound_vehicles(self, key_id: str) -> list[str]:
        """The ids of the vehicles bound to a key, sorted."""
        with self._read() as session:
            return sorted(session.scalars(_bound(_storable("key_id", key_id))))

    def authenticate(self, token: str) -> ApiKeyRecord | None:
        """The key a token belongs to, or None if it is malformed, unknown, wrong or revoked."""
        parts = token.split("_", 2)
        if len(parts) != 3 or parts[0] != API_KEY_PREFIX or not _KEY_ID.match(parts[1]):
            return None
        with self._read() as session:
            row = session.get(m.ApiKey, parts[1])
        if row is None or not hmac.compare_digest(_hash_token(token), row.secret_sha256):
            return None
        return None if row.revoked_at is not None else _key_record(row)

    def revoke_api_key(self, key_id: str) -> ApiKeyRecord:
        """Revoke a key (it authenticates no more); revoking twice keeps the first time."""
        with self._write.begin() as session:
            row = session.get(m.ApiKey, _storable("key_id", key_id))
            if row is None:
                raise NotFound("api key", key_id)
            if row.revoked_at is None:
                row.revoked_at = m.utcnow()
            return _key_record(row)

    def list_api_keys(self) -> list[ApiKeyRecord]:
        with self._read() as session:
            return [
                _key_record(row) for row in session.scalars(select(m.ApiKey).order_by(m.ApiKey.created_at))
            ]
