"""Prior requests: recording each served prior and reading them back, by vehicle and as a key may see
them (those it made and those for the vehicles bound to it)."""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from typing import Any

from sqlalchemy import or_, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from fleet_registry import models as m
from fleet_registry.converters import prior_record
from fleet_registry.errors import NotFound
from fleet_registry.inputs import check_page, storable
from fleet_registry.keys import bound_ids, has_binding
from fleet_registry.records import NewPrior, PriorRecord, latent_points
from fleet_registry.sessions import RegistryBase


def prior_columns(prior: NewPrior) -> dict[str, Any]:
    """The ``prior_requests`` columns of ``prior`` (all but the id, the creation time and the latent
    points), as the ORM stores them."""
    return dict(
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
        ood_score=prior.ood_score,
        ood_threshold=prior.ood_threshold,
        phases_ms=prior.phases_ms,
        platform=prior.platform,
    )


class PriorsMixin(RegistryBase):
    """The registry's prior requests."""

    def record_prior(self, prior: NewPrior, latent: Sequence[Sequence[float]] | None = None) -> PriorRecord:
        """Store a served prior; its library, vehicle and API key (when given) must exist. ``latent``:
        its window embeddings in the library's first two PCA coordinates (:func:`latent_points`), read
        back by :meth:`prior_latent`.

        The foreign keys check them in the insert itself; the references are looked up only when it
        fails, to name the missing one (looking them up first doubled the cost of every request's record).
        """
        points = None if latent is None else latent_points(latent)  # refused before anything is written
        row = m.PriorRequest(id=uuid.uuid4().hex, **prior_columns(prior), latent=points)
        try:
            with self._write.begin() as session:
                session.add(row)
                session.flush()
                return prior_record(row)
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
            return prior_record(_visible(session, request_id, visible_to))

    def prior_latent(
        self, request_id: str, *, visible_to: str | None = None, limit: int = 100, offset: int = 0
    ) -> tuple[int, list[list[float]]]:
        """(total, page) of a prior's window embeddings in the library's first two PCA coordinates, in
        time order (total 0 for a prior recorded before they were kept); visible as for :meth:`get_prior`."""
        check_page(limit, offset)
        with self._read() as session:
            points = _visible(session, request_id, visible_to).latent or []
            return len(points), points[offset : offset + limit]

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
        check_page(limit, offset)
        query = select(m.PriorRequest)
        with self._read() as session:
            if vehicle_id is not None:
                if session.get(m.Vehicle, storable("vehicle_id", vehicle_id)) is None or (
                    visible_to is not None and not has_binding(session, visible_to, vehicle_id)
                ):
                    raise NotFound("vehicle", vehicle_id)
                # A bound vehicle's whole history is the key's to read, whoever requested it.
                query = query.where(m.PriorRequest.vehicle_id == vehicle_id)
            elif visible_to is not None:
                query = query.where(
                    or_(
                        m.PriorRequest.api_key_id == visible_to,
                        m.PriorRequest.vehicle_id.in_(bound_ids(visible_to)),
                    )
                )
            query = (
                query.order_by(m.PriorRequest.created_at.desc(), m.PriorRequest.id)
                .limit(limit)
                .offset(offset)
            )
            return [prior_record(row) for row in session.scalars(query)]


def _visible(session: Session, request_id: str, visible_to: str | None) -> m.PriorRequest:
    """The prior request's row, or NotFound when there is none or ``visible_to`` may not see it."""
    row = session.get(m.PriorRequest, storable("request_id", request_id))
    if row is None or not (
        visible_to is None
        or row.api_key_id == visible_to
        or (row.vehicle_id is not None and has_binding(session, visible_to, row.vehicle_id))
    ):
        raise NotFound("prior request", request_id)
    return row
