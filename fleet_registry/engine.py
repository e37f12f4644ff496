"""The registry's database: the engine for a SQLite file or a PostgreSQL URL (SQLite with WAL, foreign
keys and write transactions that take the write lock up front) and the Alembic migration to head."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config as AlembicConfig
from sqlalchemy import Connection, Engine, create_engine, event, text
from sqlalchemy.engine import make_url

from fleet_registry.errors import InvalidInput

SQLITE_BUSY_TIMEOUT_S = 30.0  # s, how long a SQLite writer waits for the write lock
# The execution options of a write transaction: SQLite begins it with BEGIN IMMEDIATE (the begin hook).
IMMEDIATE = {"sqlite_begin": "IMMEDIATE"}

_MIGRATIONS = Path(__file__).parent / "migrations"
_PG_MIGRATION_LOCK = 7_261_001  # an arbitrary advisory lock id: one process migrates at a time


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
    with engine.execution_options(**IMMEDIATE).begin() as connection:
        if connection.dialect.name == "postgresql":
            connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": _PG_MIGRATION_LOCK})
        config.attributes["connection"] = connection
        command.upgrade(config, "head")


def schema_revision(engine: Engine) -> str | None:
    """The schema's Alembic revision in the database (None before the first migration)."""
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()
