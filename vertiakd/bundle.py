"""The bundle format: everything a server or a client needs from training, versioned by content hash.

A bundle is a directory::

    manifest.json          BundleManifest: format, version, preset, provenance, metrics, files table
    <name>.safetensors     a group of named tensors (model weights, PCA components, cluster arrays)
    <name>.json            a JSON document (model configs, descriptor tables, normalisation statistics)

The version is the sha256 of the files table (every file's name and sha256), so two bundles with the
same content have the same version whatever their provenance. Never pickle: tensors go through
safetensors, everything else through JSON. :meth:`Bundle.open` verifies every file's hash.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

BUNDLE_FORMAT = "vertiakd-bundle"
BUNDLE_FORMAT_VERSION = 1
MANIFEST = "manifest.json"
# The bundle document (``descriptors.json``) holding the descriptor table: cluster sizes, centroids in
# PCA space, the member vehicles and worlds, alpha*_k (:func:`vertiakd.library.descriptor_table`); the
# registry copies it into the library row on publish.
DESCRIPTOR_DOCUMENT = "descriptors"
# A bundle file's name is what BundleWriter writes: <name>.safetensors or <name>.json, <name> 1-100 of
# a-z 0-9 _ -. One path component that cannot be absolute, '..', hidden or hold a NUL, so no manifest
# can name a file outside its bundle's folder and no archive member a path outside where it unpacks.
_FILE_NAME = re.compile(r"[a-z0-9_-]{1,100}\.(safetensors|json)")


class BundleError(ValueError):
    """A bundle is missing, malformed or corrupted; the message names the file at fault."""


class FileEntry(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int = Field(ge=0)


class BundleManifest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    format: str = BUNDLE_FORMAT
    format_version: int = BUNDLE_FORMAT_VERSION
    version: str = Field(pattern=r"^[0-9a-f]{64}$", description="sha256 of the files table")
    preset: str
    config_digest: str
    files: dict[str, FileEntry]
    provenance: dict[str, Any] = Field(default_factory=dict)  # commit, seed, command, timings
    metrics: dict[str, Any] = Field(default_factory=dict)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def content_version(files: dict[str, FileEntry]) -> str:
    """The bundle version: sha256 over the sorted ``name:sha256`` lines of the files table."""
    table = "\n".join(f"{name}:{files[name].sha256}" for name in sorted(files))
    return sha256_bytes(table.encode())


def check_file_name(name: str) -> str:
    """``name`` if it is a bundle file's name (and not the manifest's), else BundleError. Decided on the
    name alone, before any file is looked at, so the answer tells nothing of what exists on disk."""
    if name == MANIFEST or not _FILE_NAME.fullmatch(name):
        raise BundleError(
            f"{name[:120]!r}: not a bundle file name (plain file names only: <name>.safetensors or "
            f"<name>.json, <name> 1-100 of a-z 0-9 _ -, not {MANIFEST})"
        )
    return name


def _to_tensor(value: torch.Tensor | np.ndarray) -> torch.Tensor:
    t = torch.as_tensor(value)
    return t.detach().contiguous().cpu()


class BundleWriter:
    """Collects tensor groups and documents in memory, then writes a bundle atomically."""

    def __init__(self) -> None:
        self._files: dict[str, bytes] = {}

    def add_tensors(self, name: str, tensors: Mapping[str, torch.Tensor | np.ndarray]) -> None:
        """A group of named tensors -> ``<name>.safetensors``."""
        file = check_file_name(f"{name}.safetensors")
        if not tensors:
            raise BundleError(f"tensor group {name!r} is empty")
        self._files[file] = st_save({k: _to_tensor(v) for k, v in sorted(tensors.items())})

    def add_document(self, name: str, document: Any) -> None:
        """A JSON-serialisable object -> ``<name>.json`` (canonical: sorted keys)."""
        file = check_file_name(f"{name}.json")
        try:
            text = json.dumps(document, sort_keys=True, indent=1, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise BundleError(f"document {name!r} is not JSON-serialisable: {exc}") from exc
        self._files[file] = text.encode()

    def write(
        self,
        directory: str | os.PathLike[str],
        *,
        preset: str,
        config_digest: str,
        provenance: dict[str, Any] | None = None,
        metrics: dict[str, Any] | None = None,
    ) -> BundleManifest:
        """Write to ``directory`` (replacing a previous bundle there) via a temp dir and a rename."""
        if not self._files:
            raise BundleError("nothing to write: add tensors or documents first")
        files = {n: FileEntry(sha256=sha256_bytes(b), bytes=len(b)) for n, b in self._files.items()}
        manifest = BundleManifest(
            version=content_version(files),
            preset=preset,
            config_digest=config_digest,
            files=files,
            provenance=provenance or {},
            metrics=metrics or {},
        )
        target = Path(directory)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}."))
        try:
            for name, data in self._files.items():
                (tmp / name).write_bytes(data)
            (tmp / MANIFEST).write_text(manifest.model_dump_json(indent=1))
            if target.exists():
                old = target.with_name(f".{target.name}.old")
                shutil.rmtree(old, ignore_errors=True)
                target.rename(old)
                tmp.rename(target)
                shutil.rmtree(old)
            else:
                tmp.rename(target)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return manifest


class Bundle:
    """A bundle opened from disk; every file verified against the manifest on open."""

    def __init__(self, directory: Path, manifest: BundleManifest, data: dict[str, bytes]):
        self.directory = directory
        self.manifest = manifest
        self._data = data

    @property
    def version(self) -> str:
        return self.manifest.version

    @classmethod
    def open(cls, directory: str | os.PathLike[str]) -> Bundle:
        root = Path(directory)
        path = root / MANIFEST
        if not path.is_file():
            raise BundleError(f"{root} is not a bundle: {MANIFEST} is missing")
        try:
            manifest = BundleManifest.model_validate_json(path.read_text())
        except (ValidationError, UnicodeDecodeError) as exc:
            raise BundleError(f"{MANIFEST} is malformed: {exc}") from exc
        if manifest.format != BUNDLE_FORMAT or manifest.format_version != BUNDLE_FORMAT_VERSION:
            raise BundleError(
                f"{MANIFEST}: unsupported format {manifest.format!r} v{manifest.format_version} "
                f"(this code reads {BUNDLE_FORMAT!r} v{BUNDLE_FORMAT_VERSION})"
            )
        for name in manifest.files:
            check_file_name(name)
        if content_version(manifest.files) != manifest.version:
            raise BundleError(f"{MANIFEST}: version does not match the files table")
        data = {}
        for name, entry in manifest.files.items():
            file = root / name
            if not file.is_file():
                raise BundleError(f"{name}: missing from the bundle")
            blob = file.read_bytes()
            if sha256_bytes(blob) != entry.sha256:
                raise BundleError(f"{name}: content hash mismatch (corrupted or edited)")
            if len(blob) != entry.bytes:  # the registry stores the size the manifest gives
                raise BundleError(f"{name}: {len(blob)} bytes but {MANIFEST} says {entry.bytes}")
            data[name] = blob
        return cls(root, manifest, data)

    def file_bytes(self, name: str) -> bytes:
        try:
            return self._data[name]
        except KeyError:
            raise BundleError(f"{name}: not in bundle {self.version[:12]}") from None

    def tensors(self, name: str) -> dict[str, torch.Tensor]:
        return st_load(self.file_bytes(f"{name}.safetensors"))

    def document(self, name: str) -> Any:
        return json.loads(self.file_bytes(f"{name}.json"))

    def has(self, name: str) -> bool:
        return f"{name}.safetensors" in self._data or f"{name}.json" in self._data
