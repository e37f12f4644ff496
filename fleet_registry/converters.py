"""Database rows to the detached records the registry returns (``fleet_registry.records``)."""

from __future__ import annotations

import numpy as np

from fleet_registry import models as m
from fleet_registry.records import (
    ActivationRecord,
    ApiKeyRecord,
    LibraryRecord,
    PriorRecord,
    VehicleRecord,
)
from vertiakd.bundle import BundleManifest
from vertiakd.config import VehicleConfig


def vehicle_record(row: m.Vehicle) -> VehicleRecord:
    values = (row.mass_scale, row.tire_friction, row.spring_scale)  # all set or all NULL (a check)
    configuration = None if values[0] is None else VehicleConfig.from_array(np.array(values, dtype=float))
    return VehicleRecord(
        id=row.id,
        name=row.name,
        configuration=configuration,
        created_at=row.created_at,
        platform=row.platform,
    )


def library_record(row: m.Library, active_version: str | None) -> LibraryRecord:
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


def activation_record(row: m.LibraryActivation) -> ActivationRecord:
    return ActivationRecord(
        id=row.id,
        library_version=row.library_version,
        action=row.action,
        actor=row.actor,
        activated_at=row.activated_at,
    )


def key_record(row: m.ApiKey) -> ApiKeyRecord:
    return ApiKeyRecord(
        id=row.id,
        name=row.name,
        scopes=tuple(row.scopes),
        created_at=row.created_at,
        revoked_at=row.revoked_at,
    )


def prior_record(row: m.PriorRequest) -> PriorRecord:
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
        ood_score=row.ood_score,
        ood_threshold=row.ood_threshold,
        phases_ms=row.phases_ms,
        platform=row.platform,
    )
