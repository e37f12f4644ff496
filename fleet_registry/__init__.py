"""The fleet registry: persistence for the fleet server (vehicles, library versions and the active
library, bundle artifacts on disk, prior requests, API keys). ``open_registry`` is the entry point;
``fleet_registry.defaults`` holds the environment names and default locations the server shares."""

from fleet_registry.engine import schema_revision
from fleet_registry.errors import Conflict, CorruptArtifactError, InvalidInput, NotFound, RegistryError
from fleet_registry.records import (
    ActivationRecord,
    ApiKeyRecord,
    BundleFiles,
    LibraryRecord,
    NewPrior,
    PriorRecord,
    Published,
    VehicleRecord,
)
from fleet_registry.repository import (
    DESCRIPTOR_DOCUMENT,
    MAX_OFFSET,
    SCOPES,
    Registry,
    migrate,
    open_registry,
)
from fleet_registry.store import ArtifactStore

__all__ = [
    "DESCRIPTOR_DOCUMENT",
    "MAX_OFFSET",
    "SCOPES",
    "ActivationRecord",
    "ApiKeyRecord",
    "ArtifactStore",
    "BundleFiles",
    "Conflict",
    "CorruptArtifactError",
    "InvalidInput",
    "LibraryRecord",
    "NewPrior",
    "NotFound",
    "PriorRecord",
    "Published",
    "Registry",
    "RegistryError",
    "VehicleRecord",
    "migrate",
    "open_registry",
    "schema_revision",
]
