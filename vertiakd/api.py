"""The fleet server's HTTP contract (``/v1``): every request and response body, in one home that the
server (``server/``) and the SDK (``client/sdk.py``) both import. Pydantic models only.

Errors are always :class:`ErrorResponse` ``{"error": code, "field": name or null, "detail": text}``;
``field`` names the request field at fault (``log``, ``log.x_next``, ``config``, ``vehicle_id``, ...).

``POST /v1/priors`` takes multipart form data, not JSON: a file field ``log`` (the log format of
:mod:`vertiakd.logs`) and optional text fields ``config`` (``"mass_scale,tire_friction,spring_scale"``
or the JSON of :class:`~vertiakd.config.VehicleConfig` or of a 3-list) and ``vehicle_id``.
``POST /v1/libraries`` takes a file field ``bundle`` (:mod:`vertiakd.bundle_tar`) and ``activate``.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from vertiakd.bundle import FileEntry
from vertiakd.config import VEHICLE_ID_PATTERN, VehicleConfig

API_PREFIX = "/v1"
API_KEY_HEADER = "X-API-Key"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ErrorResponse(_Model):
    error: str = Field(description="a short machine-readable code, e.g. not_found, invalid_log")
    field: str | None = Field(description="the request field at fault, when one is")
    detail: str = Field(description="what is wrong, for people")


# --- priors ---------------------------------------------------------------------------------------


class DescriptorScore(_Model):
    descriptor: int = Field(description="descriptor (cluster) id in the library")
    swd: float = Field(description="sliced Wasserstein distance from the log's embeddings")
    weight: float = Field(description="w_k, proportional to swd^-2, summing to 1 over all descriptors")
    retained: bool = Field(description="whether its coefficients formed alpha_prior")


class Prior(_Model):
    """A served prior, as stored in the registry (``GET /v1/priors/{id}``)."""

    request_id: str
    created_at: datetime
    library_version: str
    vehicle_id: str | None
    configuration: VehicleConfig | None = Field(description="the configuration the embeddings used")
    conditional: bool = Field(description="conditional embeddings (configuration given) or not")
    alpha_prior: list[float]
    descriptors: list[DescriptorScore] = Field(description="every descriptor, ranked by weight")
    retained: list[int] = Field(description="ids of the retained descriptors, best first")
    out_of_distribution: bool = Field(description="embeddings farther from every descriptor than the fleet's")
    warnings: list[str]
    latency_ms: float = Field(description="server time to compute the prior")
    requested_by: str | None = Field(description="name of the API key that asked")
    ood_score: float | None = Field(
        description="nearest-descriptor SWD over the fleet's threshold; > 1 is OOD (null: recorded before "
        "the registry kept it)"
    )
    ood_threshold: float | None = Field(
        description="nearest-descriptor SWD that the fleet's held-out windows stay below (its OOD quantile)"
    )
    phases_ms: dict[str, float] | None = Field(
        description="ms the request spent in each phase: upload, read (the log), queue (for a prior "
        "slot), engine (null: recorded before the registry kept them)"
    )
    platform: str | None = Field(
        description="the vehicle's platform, as its log (metadata extra.platform) or its registration "
        "names it; null: neither names one"
    )


class PriorResponse(Prior):
    """``POST /v1/priors``: the stored prior and what only the computation knows."""

    transitions: int = Field(description="transitions in the uploaded log")
    windows: int = Field(description="embedding windows the prior was computed from")
    config_source: Literal["request", "vehicle"] | None = Field(
        description="where the configuration came from: the request's config field, the registered "
        "vehicle, or none (unconditional)"
    )


# --- vehicles -------------------------------------------------------------------------------------


class VehicleCreate(_Model):
    id: str = Field(pattern=VEHICLE_ID_PATTERN, description="URL-safe id, 1-64 characters")
    name: str = Field(min_length=1, max_length=200)
    configuration: VehicleConfig | None = None
    platform: str | None = Field(
        default=None,
        pattern=VEHICLE_ID_PATTERN,
        description="its platform (e.g. trailer), 1-64 URL-safe characters; a platform without the "
        "paper's configuration registers none, and its priors are unconditional",
    )


class Vehicle(_Model):
    id: str
    name: str
    configuration: VehicleConfig | None
    created_at: datetime
    platform: str | None


class VehicleDetail(Vehicle):
    priors: list[Prior] = Field(description="its prior requests, newest first")


# --- libraries ------------------------------------------------------------------------------------


class Library(_Model):
    version: str = Field(description="the bundle's content hash")
    preset: str
    config_digest: str
    created_at: datetime
    active: bool
    metrics: dict[str, Any]
    provenance: dict[str, Any]
    files: dict[str, FileEntry]
    has_descriptors: bool


class Published(_Model):
    library: Library
    created: bool = Field(description="False: this version was already published; nothing changed")
    activated: bool


class ActivateRequest(_Model):
    version: str = Field(min_length=8, max_length=64, description="a version or a unique prefix of it")


class Activation(_Model):
    library_version: str
    action: Literal["activate", "rollback"]
    actor: str | None
    activated_at: datetime


class Page(_Model):
    """Where a page of a paginated list lies in the whole."""

    total: int = Field(description="items in the whole list")
    offset: int = Field(description="index of this page's first item in the whole list")


class ActivationPage(Page):
    """``GET /v1/libraries/activations``: switches of the active library, newest first."""

    items: list[Activation]


class LatentPoint(_Model):
    x: float = Field(description="first PCA coordinate of the library's latent space")
    y: float = Field(description="second PCA coordinate")


class DescriptorPoint(LatentPoint):
    descriptor: int = Field(description="the descriptor (cluster) this training window belongs to")
    vehicle: str = Field(description="the training vehicle that drove it")
    world: str = Field(description="the world it was driven in")


class DescriptorEmbeddings(Page):
    """``GET /v1/descriptors/embeddings``: the fleet's training windows in the library's latent space."""

    library_version: str
    mode: Literal["conditional", "unconditional"]
    items: list[DescriptorPoint]


class PriorEmbeddings(Page):
    """``GET /v1/priors/{id}/embeddings``: a prior's log windows in its library's latent space, in time
    order (at most 2000, evenly spaced over longer logs; none for priors recorded before they were kept)."""

    request_id: str
    library_version: str
    items: list[LatentPoint]


class Descriptors(_Model):
    library_version: str
    descriptors: Any = Field(
        description="the library's descriptor document: clusters with sizes, centroids in PCA space, "
        "the training vehicles and worlds each holds"
    )


# --- health ---------------------------------------------------------------------------------------


class Health(_Model):
    status: Literal["ok"] = "ok"
    version: str = Field(description="the server's package version")


class Ready(_Model):
    status: Literal["ready", "not_ready"]
    library_version: str | None
    reason: str | None = None
