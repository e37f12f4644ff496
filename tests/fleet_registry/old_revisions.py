"""Rows as a registry of an older schema revision stored them, written below the ORM (whose models are
today's and name columns an old schema lacks), for the migration tests."""

from __future__ import annotations

import uuid

from sqlalchemy import Engine, insert

from fleet_registry import NewPrior
from fleet_registry import models as m

ADDED_IN_0003 = ("ood_score", "ood_threshold", "phases_ms", "latent")


def insert_prior_before_0003(engine: Engine, prior: NewPrior) -> str:
    """Store ``prior`` with the columns prior_requests had before revision 0003; returns its id."""
    request_id = uuid.uuid4().hex
    values = dict(
        id=request_id,
        created_at=m.utcnow(),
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
    assert not set(values) & set(ADDED_IN_0003)
    with engine.begin() as connection:
        connection.execute(insert(m.PriorRequest.__table__).values(**values))
    return request_id
