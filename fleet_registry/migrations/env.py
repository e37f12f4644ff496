"""Alembic environment of the fleet registry. ``fleet_registry.engine.migrate`` hands in an open
connection; run from the command line (``alembic revision --autogenerate -m ...`` in the repository
root, configured by ``[tool.alembic]`` in pyproject.toml) it connects to ``$VERTIAKD_REGISTRY_URL``."""

from __future__ import annotations

from alembic import context
from sqlalchemy import Connection

from fleet_registry import defaults
from fleet_registry.models import Base


def run() -> None:
    connection = context.config.attributes.get("connection")
    if connection is not None:
        _run(connection)
        return
    from fleet_registry.engine import create_registry_engine

    engine = create_registry_engine(defaults.registry_url())
    with engine.begin() as own:
        _run(own)
    engine.dispose()


def _run(connection: Connection) -> None:
    # render_as_batch: SQLite alters a table by copying it; batch mode writes migrations that way.
    context.configure(connection=connection, target_metadata=Base.metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


run()
