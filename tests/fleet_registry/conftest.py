"""Fixtures: every ``registry`` test runs on SQLite (a file under tmp_path) and on PostgreSQL (its own
schema in the ``test`` database, dropped afterwards). PostgreSQL cases skip, saying why, only when
the server is unreachable; ``VERTIAKD_TEST_PG_URL`` points them elsewhere."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import torch
from sqlalchemy.orm import Session

from fleet_registry import DESCRIPTOR_DOCUMENT, Registry, open_registry
from fleet_registry import models as m
from tests.pg import registry_url
from vertiakd.bundle import BundleManifest, BundleWriter, FileEntry, content_version


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    with registry_url(request.param, tmp_path) as url:
        yield url


@pytest.fixture
def registry(db_url: str, tmp_path: Path) -> Iterator[Registry]:
    with open_registry(db_url, tmp_path / "artifacts") as reg:
        yield reg


DESCRIPTORS = {
    "clusters": [
        {"id": 0, "size": 40, "centroid": [0.1, -0.2], "vehicles": ["v0", "v1"], "worlds": [1, 2]},
        {"id": 1, "size": 25, "centroid": [-0.3, 0.4], "vehicles": ["v2"], "worlds": [2]},
    ]
}


@pytest.fixture
def make_bundle(tmp_path: Path) -> Callable[..., Path]:
    """``make_bundle(seed)`` writes a small bundle (tensors + documents) whose version depends on seed."""

    def make(seed: int = 0, *, descriptors: bool = True) -> Path:
        g = torch.Generator().manual_seed(seed)
        writer = BundleWriter()
        writer.add_tensors("basis", {"weight": torch.randn(4, 3, generator=g), "bias": torch.zeros(3)})
        writer.add_tensors("coefficients", {"alpha": torch.randn(2, 8, generator=g, dtype=torch.float64)})
        writer.add_document("config", {"seed": seed, "basis": 8})
        if descriptors:
            writer.add_document(DESCRIPTOR_DOCUMENT, DESCRIPTORS)
        path = tmp_path / "bundles" / f"b{seed}-{int(descriptors)}"
        writer.write(
            path, preset="quick", config_digest=f"digest-{seed}", metrics={"val_mse": 0.01 * (seed + 1)}
        )
        return path

    return make


def _store_unchecked(registry: Registry, files: dict[str, bytes]) -> str:
    entries = {
        name: FileEntry(sha256=registry.store.put(data), bytes=len(data)) for name, data in files.items()
    }
    version = content_version(entries)
    manifest = BundleManifest(version=version, preset="quick", config_digest="d", files=entries)
    with Session(registry.engine) as session, session.begin():
        session.add(
            m.Library(
                version=version,
                preset="quick",
                config_digest="d",
                manifest=manifest.model_dump(mode="json"),
                metrics={},
            )
        )
        session.flush()
        session.add_all(
            m.LibraryArtifact(library_version=version, name=name, sha256=entry.sha256, bytes=entry.bytes)
            for name, entry in entries.items()
        )
    return version


@pytest.fixture
def store_unchecked() -> Callable[[Registry, dict[str, bytes]], str]:
    """``store_unchecked(registry, files)`` stores a library of ``files`` (name -> bytes) the way versions
    before file names were checked stored whatever a manifest named (blobs put, rows written, the names
    as given) and returns its version."""
    return _store_unchecked
