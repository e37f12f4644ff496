"""Errors of the fleet registry. The server maps them to HTTP statuses: NotFound -> 404,
Conflict -> 409, InvalidInput -> 422, CorruptArtifactError -> 500 (the registry's own fault)."""

from __future__ import annotations


class RegistryError(Exception):
    """Base class of every error the registry raises on purpose."""


class NotFound(RegistryError, LookupError):
    """An id that names nothing in the registry."""

    def __init__(self, kind: str, key: str):
        super().__init__(f"{kind} {key!r} not found")
        self.kind = kind
        self.key = key


class Conflict(RegistryError):
    """The request contradicts the registry's state (duplicate id, nothing to roll back to, a race)."""


class InvalidInput(RegistryError, ValueError):
    """A value the registry refuses to store; ``field`` names it."""

    def __init__(self, field: str, message: str):
        super().__init__(f"{field}: {message}")
        self.field = field


class CorruptArtifactError(RegistryError):
    """An artifact on disk is missing or no longer matches its sha256; it is never served."""

    def __init__(self, sha256: str, reason: str):
        super().__init__(f"artifact {sha256}: {reason}")
        self.sha256 = sha256
