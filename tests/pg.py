"""The test PostgreSQL server (``VERTIAKD_TEST_PG_URL``, default the machine's at 127.0.0.1:5432, database
``test``): a schema of its own per test, dropped afterwards, so tests never see each other's rows."""

from __future__ import annotations

import functools
import os
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from sqlalchemy import create_engine, text

PG_URL = os.environ.get("VERTIAKD_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


@functools.cache
def pg_unreachable() -> str | None:
    """Why PostgreSQL cannot be used (a skip reason), or None when it answers."""
    engine = create_engine(PG_URL, connect_args={"connect_timeout": 3})
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
    except Exception as exc:
        return f"PostgreSQL unreachable at {PG_URL}: {type(exc).__name__}: {str(exc).splitlines()[0]}"
    finally:
        engine.dispose()
    return None


@contextmanager
def pg_schema() -> Iterator[str]:
    """A registry URL whose tables live in a fresh schema, dropped (with them) when the block exits."""
    schema = f"test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(PG_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f'CREATE SCHEMA "{schema}"'))
    try:
        yield f"{PG_URL}?options=-csearch_path%3D{schema}"
    finally:
        with admin.connect() as connection:
            connection.execute(text(f'DROP SCHEMA "{schema}" CASCADE'))
        admin.dispose()


@contextmanager
def registry_url(backend: str, tmp_path: Path) -> Iterator[str]:
    """A fresh registry's URL: a SQLite file under ``tmp_path``, or a PostgreSQL schema (the test skips,
    saying why, when PostgreSQL does not answer)."""
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path}/registry.db"
        return
    reason = pg_unreachable()
    if reason:
        pytest.skip(reason)
    with pg_schema() as url:
        yield url
