"""Where the registry lives unless told otherwise. The CLI and the server's settings class read the
same environment variables (``VERTIAKD_REGISTRY_URL``, ``VERTIAKD_ARTIFACT_DIR``) and fall back to the
same defaults, both relative to the working directory."""

from __future__ import annotations

import os
from pathlib import Path

REGISTRY_URL_ENV = "VERTIAKD_REGISTRY_URL"
ARTIFACT_DIR_ENV = "VERTIAKD_ARTIFACT_DIR"
DEFAULT_REGISTRY_URL = "sqlite:///runs/registry/registry.db"
DEFAULT_ARTIFACT_DIR = "runs/registry/artifacts"


def registry_url(explicit: str | None = None) -> str:
    """``explicit`` if given, else ``$VERTIAKD_REGISTRY_URL``, else the SQLite file under ``runs/``."""
    return explicit or os.environ.get(REGISTRY_URL_ENV) or DEFAULT_REGISTRY_URL


def artifact_dir(explicit: str | os.PathLike[str] | None = None) -> Path:
    """``explicit`` if given, else ``$VERTIAKD_ARTIFACT_DIR``, else ``runs/registry/artifacts``."""
    return Path(explicit or os.environ.get(ARTIFACT_DIR_ENV) or DEFAULT_ARTIFACT_DIR)
