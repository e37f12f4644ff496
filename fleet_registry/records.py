"""What the repository returns and takes: plain frozen dataclasses, detached from any database session,
so the server can keep, serialise and share them across threads."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from fleet_registry.errors import InvalidInput
from vertiakd.bundle import BundleManifest
from vertiakd.config import VEHICLE_ID_RULE, VehicleConfig, is_vehicle_id


@dataclass(frozen=True, kw_only=True)
class VehicleRecord:
    id: str
    name: str
    configuration: VehicleConfig | None
    created_at: datetime
    platform: str | None = None


@dataclass(frozen=True, kw_only=True)
class LibraryRecord:
    version: str  # the bundle's content hash
    preset: str
    config_digest: str
    manifest: BundleManifest
    metrics: dict[str, Any]
    descriptors: Any | None  # the bundle's descriptor table (DESCRIPTOR_DOCUMENT), if it has one
    created_at: datetime
    active: bool


@dataclass(frozen=True, kw_only=True)
class Published:
    library: LibraryRecord
    created: bool  # False: this version was already in the registry and nothing changed


@dataclass(frozen=True, kw_only=True)
class ActivationRecord:
    id: int
    library_version: str
    action: str  # "activate" or "rollback"
    actor: str | None
    activated_at: datetime


@dataclass(frozen=True, kw_only=True)
class BundleFiles:
    """A library's manifest and the verified bytes of every file it names."""

    manifest: BundleManifest
    files: dict[str, bytes]


@dataclass(frozen=True, kw_only=True)
class ApiKeyRecord:
    id: str  # the token's public prefix
    name: str
    scopes: tuple[str, ...]
    created_at: datetime
    revoked_at: datetime | None

    def has_scope(self, scope: str) -> bool:
        """Whether the key holds ``scope``: admin holds every scope (see ``fleet_registry.SCOPES``)."""
        return scope in self.scopes or "admin" in self.scopes


MAX_LATENT_POINTS = 2000  # window embeddings kept per prior: a one-hour log at stride 5 has 7200


def latent_points(points: Sequence[Sequence[float]]) -> list[list[float]]:
    """A prior's window embeddings in the library's first two PCA coordinates, (n, 2) with n at most
    :data:`MAX_LATENT_POINTS`, as stored; InvalidInput names what is wrong."""
    out = [list(_finite_floats("latent", p)) for p in points]
    if any(len(p) != 2 for p in out):
        raise InvalidInput("latent", "every point must be two coordinates")
    if len(out) > MAX_LATENT_POINTS:
        raise InvalidInput("latent", f"holds {len(out)} points, more than {MAX_LATENT_POINTS}")
    return out


def _finite_floats(name: str, values: Sequence[float]) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    bad = [i for i, v in enumerate(out) if not math.isfinite(v)]
    if bad:
        raise InvalidInput(name, f"entries {bad} are not finite")
    return out


@dataclass(frozen=True, kw_only=True)
class NewPrior:
    """One served prior, as the server hands it to :meth:`Registry.record_prior`. Validated on
    construction: ``swd[i]`` and ``weights[i]`` belong to ``descriptor_ids[i]`` (ranked best first) and
    ``retained`` (the descriptors that formed ``alpha_prior``) is a subset of ``descriptor_ids``."""

    library_version: str
    conditional: bool  # the configuration was given and the conditional embeddings were used
    descriptor_ids: tuple[int, ...]
    swd: tuple[float, ...]
    weights: tuple[float, ...]
    retained: tuple[int, ...]
    alpha_prior: tuple[float, ...]
    latency_ms: float  # ms, server-side time to compute the prior
    vehicle_id: str | None = None
    configuration: VehicleConfig | None = None
    warnings: tuple[str, ...] = field(default=())
    ood: bool = False
    api_key_id: str | None = None
    requested_by: str | None = None
    ood_score: float | None = None  # nearest-descriptor SWD over the fleet's threshold (> 1: OOD)
    ood_threshold: float | None = None
    phases_ms: dict[str, float] | None = None  # ms per request phase (upload, read, queue, engine)
    platform: str | None = None  # the platform the log or the vehicle names

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: normalise sequences to tuples once, here
        for name in ("ood_score", "ood_threshold"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value >= 0):
                raise InvalidInput(name, f"{value} must be a finite number >= 0")
        if self.platform is not None and not is_vehicle_id(self.platform):
            raise InvalidInput("platform", f"{self.platform!r} must be {VEHICLE_ID_RULE}")
        if self.phases_ms is not None:
            values = _finite_floats("phases_ms", list(self.phases_ms.values()))
            set_(self, "phases_ms", {str(k): v for k, v in zip(self.phases_ms, values, strict=True)})

        set_(self, "descriptor_ids", tuple(int(i) for i in self.descriptor_ids))
        set_(self, "retained", tuple(int(i) for i in self.retained))
        set_(self, "swd", _finite_floats("swd", self.swd))
        set_(self, "weights", _finite_floats("weights", self.weights))
        set_(self, "alpha_prior", _finite_floats("alpha_prior", self.alpha_prior))
        set_(self, "warnings", tuple(str(w) for w in self.warnings))
        n = len(self.descriptor_ids)
        if n == 0:
            raise InvalidInput("descriptor_ids", "is empty")
        if len(set(self.descriptor_ids)) != n:
            raise InvalidInput("descriptor_ids", f"has repeated ids {list(self.descriptor_ids)}")
        for name in ("swd", "weights"):
            if len(getattr(self, name)) != n:
                raise InvalidInput(name, f"has {len(getattr(self, name))} entries for {n} descriptor_ids")
        if not self.retained or not set(self.retained) <= set(self.descriptor_ids):
            raise InvalidInput(
                "retained", f"{list(self.retained)} must be a non-empty subset of descriptor_ids"
            )
        if not self.alpha_prior:
            raise InvalidInput("alpha_prior", "is empty")
        if not (math.isfinite(self.latency_ms) and self.latency_ms >= 0):
            raise InvalidInput("latency_ms", f"{self.latency_ms} must be a finite number >= 0")
        if self.conditional and self.configuration is None:
            raise InvalidInput("configuration", "a conditional prior needs the configuration it used")


@dataclass(frozen=True, kw_only=True)
class PriorRecord(NewPrior):
    id: str
    created_at: datetime
