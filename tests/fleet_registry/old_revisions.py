"""Rows as a registry of an older schema revision stored them, written below the ORM (whose models are
today's and name columns an old schema lacks), for the migration tests."""

from __future__ import annotations

import uuid

from sqlalchemy import Engine, insert

from fleet_registry import NewPrior
from fleet_registry import models as m
from fleet_registry.priors import prior_columns

ADDED_IN_0003 = ("ood_score", "ood_threshold", "phases_ms", "latent")
ADDED_IN_0004 = ("platform",)


def insert_prior_before_0003(engine: Engine, prior: NewPrior) -> str:
    """Store ``prior`` with the columns prior_requests had before revision 0003; returns its id."""
    request_id = uuid.uuid4().hex
    today = prior_columns(prior)
    later = (*ADDED_IN_0003, *ADDED_IN_0004)
    values = {k: v for k, v in today.items() if k not in later}
    values |= {"id": request_id, "created_at": m.utcnow()}
    assert not set(values) & set(later)
    with engine.begin() as connection:
        connection.execute(insert(m.PriorRequest.__table__).values(**values))
    return request_id


def insert_vehicle_before_0004(engine: Engine, vehicle_id: str, name: str) -> None:
    """Store a vehicle without a configuration with the columns vehicles had before revision 0004."""
    values = {"id": vehicle_id, "name": name, "created_at": m.utcnow()}
    with engine.begin() as connection:
        connection.execute(insert(m.Vehicle.__table__).values(**values))
