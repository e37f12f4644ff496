"""Registry records -> the HTTP models of ``vertiakd.api`` (one place for every route)."""

from __future__ import annotations

from fleet_registry import ActivationRecord, LibraryRecord, PriorRecord, VehicleRecord
from vertiakd import api


def prior_out(record: PriorRecord) -> api.Prior:
    retained = set(record.retained)
    return api.Prior(
        request_id=record.id,
        created_at=record.created_at,
        library_version=record.library_version,
        vehicle_id=record.vehicle_id,
        configuration=record.configuration,
        conditional=record.conditional,
        alpha_prior=list(record.alpha_prior),
        descriptors=[
            api.DescriptorScore(descriptor=d, swd=s, weight=w, retained=d in retained)
            for d, s, w in zip(record.descriptor_ids, record.swd, record.weights, strict=True)
        ],
        retained=list(record.retained),
        out_of_distribution=record.ood,
        warnings=list(record.warnings),
        latency_ms=record.latency_ms,
        requested_by=record.requested_by,
        ood_score=record.ood_score,
        ood_threshold=record.ood_threshold,
        phases_ms=record.phases_ms,
        platform=record.platform,
    )


def vehicle_out(record: VehicleRecord) -> api.Vehicle:
    return api.Vehicle(
        id=record.id,
        name=record.name,
        configuration=record.configuration,
        created_at=record.created_at,
        platform=record.platform,
    )


def library_out(record: LibraryRecord) -> api.Library:
    return api.Library(
        version=record.version,
        preset=record.preset,
        config_digest=record.config_digest,
        created_at=record.created_at,
        active=record.active,
        metrics=record.metrics,
        provenance=record.manifest.provenance,
        files=record.manifest.files,
        has_descriptors=record.descriptors is not None,
    )


def activation_out(record: ActivationRecord) -> api.Activation:
    return api.Activation.model_validate(record, from_attributes=True)
